"""Check a dataset against the JSON Schemas in schemas/ and the shard checksums."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import jsonschema

from falldata.dataset.layout import INFO_PATH, MANIFEST_PATH, read_json
from falldata.dataset.manifest import shard_problem
from falldata.dataset.storage import Storage
from falldata.errors import FalldataError

SCHEMAS = {INFO_PATH: "info.schema.json", MANIFEST_PATH: "falldata.schema.json"}


def load_schema(name: str) -> dict:
    return json.loads(resources.files("schemas").joinpath(name).read_text())


def validate_dataset(root: Path, checksums: bool = True) -> None:
    """Raise FalldataError on the first schema violation or checksum mismatch."""
    root = Path(root)
    for relative, schema_name in SCHEMAS.items():
        try:
            jsonschema.validate(read_json(root / relative), load_schema(schema_name))
        except jsonschema.ValidationError as exc:
            where = "/".join(str(p) for p in exc.absolute_path)
            raise FalldataError(f"{root / relative}: {exc.message} (at {where or 'top level'})") from None
    if not checksums:
        return
    storage = Storage(root)
    for shard in read_json(root / MANIFEST_PATH)["shards"]:
        problem = shard_problem(storage, shard)
        if problem is not None:
            relative, what = problem
            detail = "missing shard file" if what == "missing" else "checksum mismatch (corrupted shard)"
            raise FalldataError(f"{root / relative}: {detail}")
