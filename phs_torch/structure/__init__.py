r"""Port-Hamiltonian structure :math:`(J, R, G)`: skew J and PSD R by construction, fixed or learned
entries, constant or state-dependent; the YAML-friendly spec that builds it; the same structure in
standardised units (unit-invariant fits)."""

from .entries import check_dimension
from .inputs import InputMatrix
from .matrices import ConstantMatrix, DiagonalDissipation, FactorDissipation, SkewSymmetricMatrix
from .naming import entry_labels, has_learnable_parameters, named_entries
from .phs import PHSStructure
from .standardised import Standardisation, StandardisedStructure, standardisation_from_data
from .spec import build_structure, structure_spec, validate_structure_spec

__all__ = [
    "ConstantMatrix",
    "DiagonalDissipation",
    "FactorDissipation",
    "InputMatrix",
    "PHSStructure",
    "SkewSymmetricMatrix",
    "Standardisation",
    "StandardisedStructure",
    "build_structure",
    "check_dimension",
    "entry_labels",
    "has_learnable_parameters",
    "named_entries",
    "standardisation_from_data",
    "structure_spec",
    "validate_structure_spec",
]
