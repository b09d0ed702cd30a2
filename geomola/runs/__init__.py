"""Run folders: their layout, the typed configs of both run kinds, checkpoints, loading a trained
pretraining run, encoding frames into motion-latent codes and the code cache.

The layer between the models and the trainers/evaluators: `geomola.train` writes run folders and
`geomola.eval` reads them, and both import this package, never each other. Importing it
registers the run kinds `pretrain` and `policy` with their presets (no trainer is imported).
"""

from geomola.runs import presets as _presets  # noqa: F401  (registers the run kinds and their presets)
