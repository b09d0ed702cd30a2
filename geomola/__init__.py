"""GeoMoLa: geometry-aware motion latents for robot manipulation."""

__version__ = "0.1.0"

__all__ = ["open_dataset", "Policy", "__version__"]


def __getattr__(name: str):
    """Import the heavy parts lazily so `import geomola` stays fast."""
    if name == "open_dataset":
        from geomola.data.dataset import open_dataset

        return open_dataset
    if name == "Policy":
        from geomola.eval.policy_api import Policy

        return Policy
    raise AttributeError(name)
