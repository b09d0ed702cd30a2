"""ALOHA in simulation: gym-aloha's end-effector tasks on MuJoCo, scripted demos and their recorder.

Modules: `aloha_env` (seeded env, one small camera, rewards), `scripted` (waypoint policies),
`recorder` (ALOHA HDF5 episodes + calibration + instructions), `calibration` (the calibration
file model, shared with the ALOHA converter). Importing this package does not import MuJoCo.
"""
