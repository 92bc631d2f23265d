# A DC motor driving a torsional load (phs_torch.systems.motor_load), composed by feedback of the motor's rotor
# torque port and the load's shaft-speed port, driven by a voltage; docs/composition.md.
#
#   phs-torch compose --config composite_motor_load.yaml --out motor_load.npz
#
# Both parts are known here, so the config runs as it is; a learned part is a checkpoint instead, e.g.
#   - {name: load, checkpoint: load.ckpt, ports: [drive]}        # written by phs-torch fit or save_identification
# The composite's state stacks the parts' states (motor.x0, motor.x1, load.x0, load.x1); its inputs are the
# ports left free (motor.voltage), in the parts' order.
parts:
  - {name: motor, known: "phs_torch.systems.motor_load:motor", ports: [voltage, shaft]}
  - {name: load, known: "phs_torch.systems.motor_load:torsion_load", ports: [drive]}
connections:
  - {feedback: [motor.shaft, load.drive]}
input:
  multisine: [{amplitudes: [1.8, 1.2, 0.8], frequencies: [0.7, 2.3, 3.9], phases: [0.3, 1.2, 0.0]}]
times: {end: 10.0, step: 0.04}
x0: [0.0, 0.0, 0.0, 0.0]
num_samples: 8
seed: 0
out: motor_load.npz
