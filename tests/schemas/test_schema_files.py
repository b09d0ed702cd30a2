"""The shipped JSON Schema files are exactly what the pydantic models generate."""

from __future__ import annotations

import json

import jsonschema
import pytest

from geomola.schemas.generate import HERE, SCHEMAS, load_schema, schema_text


@pytest.mark.parametrize("file_name", sorted(SCHEMAS))
def test_schema_file_matches_models(file_name):
    text = schema_text(file_name)
    if text is None:
        pytest.skip(f"the model behind {file_name} is not part of this build")
    assert (HERE / file_name).exists(), f"run `python -m geomola.schemas.generate`: {file_name} is missing"
    assert (HERE / file_name).read_text() == text, (
        f"{file_name} drifted from its model: run `python -m geomola.schemas.generate`"
    )


def test_converted_manifest_validates_against_schema_file(synthetic_dataset):
    manifest = json.loads((synthetic_dataset / "manifest.json").read_text())
    jsonschema.validate(manifest, load_schema("manifest.schema.json"))
    broken = dict(manifest, fps="fast")
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(broken, load_schema("manifest.schema.json"))
