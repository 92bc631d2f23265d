"""Why the library draws no sample paths of a Matern prior on H: random Fourier features of its spectrum
(multivariate Student-t, Rasmussen & Williams 2006 Eq. 4.15) against those of the SE (Gaussian).

For the magnet's exact model (30 noisy derivatives, the same hyperparameters for both kernels) it draws S
posterior paths by Matheron's rule, H_s(x) = H0_s(x) + k_Hf(x, X) K_y^{-1} (y - A grad H0_s(X) - eps_s), with
the prior H0_s from F random features, and prints the variance of H(x_i) - H(x_0) over the paths divided by
the exact posterior variance of that difference (1 = right; below 1 = over-confident paths).

    python experiments/matern_features.py            # ~1 min on 1 thread, < 2 GB
"""

from __future__ import annotations

import argparse
import math

import torch
from gpytorch.kernels import MaternKernel, ScaleKernel

from phs_torch.models import ExactPHSModel
from phs_torch.structure import DiagonalDissipation, PHSStructure, SkewSymmetricMatrix
from phs_torch.systems import magnet_oscillator

DT = torch.float64
TEST = torch.tensor([[0.3, -0.2], [1.0, 0.8], [-1.0, 0.5], [0.0, 0.0], [2.0, -1.5]], dtype=DT)


def model_for(kind: str) -> ExactPHSModel:
    gen = torch.Generator().manual_seed(0)
    x = 2.5 * torch.rand(30, 2, generator=gen, dtype=DT) - 1.25
    u = 0.1 * torch.randn(30, 1, generator=gen, dtype=DT)
    dx = magnet_oscillator().derivative(x, u) + 0.05 * torch.randn(30, 2, generator=gen, dtype=DT)
    structure = PHSStructure(2, J=SkewSymmetricMatrix(2, [1.0]), R=DiagonalDissipation(2, [0.0, 0.3], [False, True]), G=[[0.0], [1.0]])
    base = ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=2)).to(DT) if kind == "matern52" else None
    model = ExactPHSModel(x, dx, structure, u, base_kernel=base)
    k = model.covar_module.base_kernel
    k.outputscale = torch.tensor(4.0, dtype=DT)
    k.base_kernel.lengthscale = torch.tensor([1.3, 1.7], dtype=DT)
    model.likelihood.noise = torch.tensor(0.01, dtype=DT)
    return model.eval()


def path_variance_ratio(model: ExactPHSModel, kind: str, F: int, S: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    X, y = model.train_x, model.train_targets
    N, n = X.shape
    kernel = model.covar_module
    sf2 = float(kernel.base_kernel.outputscale.detach())
    inv_ls = 1.0 / kernel.base_kernel.base_kernel.lengthscale.detach().reshape(-1)
    omega = torch.randn(F // 2, n, generator=gen, dtype=DT)
    if kind == "matern52":  # Student-t with 2 nu = 5 degrees of freedom
        omega = omega * (5.0 / torch.randn(F // 2, 5, generator=gen, dtype=DT).square().sum(-1, keepdim=True)).sqrt()
    omega = omega * inv_ls
    w = torch.randn(S, F, generator=gen, dtype=DT) * math.sqrt(sf2 * 2.0 / F)
    a, b = w[:, : F // 2], w[:, F // 2:]

    def prior(x):  # (S, M)
        z = x @ omega.T
        return a @ z.cos().T + b @ z.sin().T

    def prior_grad(x):  # (S, M, n), one (S, F/2) @ (F/2, M) product per component (no (S, M, F) temporary)
        z = x @ omega.T
        s, c = z.sin(), z.cos()
        return torch.stack([-a @ (s * omega[:, d]).T + b @ (c * omega[:, d]).T for d in range(x.shape[1])], -1)

    with torch.no_grad():
        A = model.structure.interconnection()
        L, _ = model.posterior_cache()
        noise = model.likelihood.noise.reshape(())
        eps = torch.randn(S, N * n, generator=gen, dtype=DT) * noise.sqrt()
        resid = y - (prior_grad(X) @ A.T).reshape(S, N * n) - eps
        v = torch.cholesky_solve(resid.T, L)  # (N n, S)
        cross = kernel.hamiltonian_cross_covariance(TEST, X)  # (M, N n)
        paths = prior(TEST) + (cross @ v).T  # (S, M)
        V = torch.linalg.solve_triangular(L, cross.T, upper=False)
        C = kernel.base_kernel(TEST, TEST).to_dense() - V.T @ V
    D = torch.eye(len(TEST), dtype=DT)[1:] - torch.eye(len(TEST), dtype=DT)[0]
    return (paths @ D.T).var(0) / (D @ C @ D.T).diagonal()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print("variance of H(x_i) - H(x_0) over the paths / exact posterior variance (4 test differences; 1 = right)")
    for kind in ("se", "matern52"):
        model = model_for(kind)
        for F in (2048, 8192, 32768):
            ratios = torch.stack([path_variance_ratio(model, kind, F, args.samples, seed) for seed in (1, 2)])
            print(f"{kind:<9} F = {F:>6}: range {float(ratios.min()):.2f} - {float(ratios.max()):.2f}   "
                  + "  ".join("/".join(f"{r:.2f}" for r in row.tolist()) for row in ratios), flush=True)


if __name__ == "__main__":
    main()
