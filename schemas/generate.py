"""Generate the JSON Schema files of the dataset contract from the pydantic models.

Run `python -m geomola.schemas.generate` after changing a model; tests fail while the files
in this folder differ from what the models produce.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

HERE = Path(__file__).resolve().parent

# file name -> (module, model or function returning a schema dict)
SCHEMAS: dict[str, tuple[str, str]] = {
    "manifest.schema.json": ("geomola.schemas.models", "Manifest"),
    "episode.schema.json": ("geomola.schemas.models", "EpisodeRecord"),
    "shard.schema.json": ("geomola.schemas.models", "ShardMeta"),
    "calibration.schema.json": ("geomola.schemas.calibration", "AlohaCalibration"),
    "inspect_report.schema.json": ("geomola.schemas.inspect_report", "InspectReport"),
}


def schema_text(file_name: str) -> str | None:
    """The schema JSON text the models produce for `file_name` (None when its module is absent)."""
    module_name, attr = SCHEMAS[file_name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            return None
        raise
    model = getattr(module, attr)
    schema = model.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["$id"] = f"https://geomola.dev/schemas/{file_name}"
    return json.dumps(schema, indent=2, sort_keys=True) + "\n"


def generate(out_dir: Path = HERE) -> list[Path]:
    """Write every schema file; returns the paths written."""
    written = []
    for name in SCHEMAS:
        text = schema_text(name)
        if text is not None:
            (out_dir / name).write_text(text)
            written.append(out_dir / name)
    return written


def load_schema(file_name: str) -> dict:
    """A shipped schema file as a dict (for validating documents with jsonschema)."""
    return json.loads((HERE / file_name).read_text())


if __name__ == "__main__":
    for p in generate():
        print(p)
