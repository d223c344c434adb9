"""Where a stage file came from, stored in the file itself.

Every stage output (``features.h5``, ``map.h5``, ``matches-*.h5``, ``poses_log.json``) records a
:class:`Provenance`: its stage, the settings it was made with, the fingerprints of the stage
files it read, and its own fingerprint (a hash of all of that). A consumer compares the
fingerprints it finds with those its inputs were made from and refuses a mismatch, naming
both files, so features of another run, a map of another scene or a map that still holds a
held-out image are never mixed silently. The whole run reuses a stage only when the file's
own fingerprint is the one it would produce now.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import h5py

from . import __version__
from .errors import DgclocError
from .io.h5 import open_h5

H5_ATTRIBUTE = "dgcloc_provenance"

# The command that makes each stage's file, for the "rebuild it with" hint.
STAGE_COMMANDS = {
    "extract": "dgcloc extract",
    "map": "dgcloc map",
    "match": "dgcloc match",
    "localize": "dgcloc localize",
}


def fingerprint(**values: Any) -> str:
    """16 hex digits of SHA-256 over the values as canonical JSON (and the dgcloc version)."""
    blob = json.dumps({"dgcloc": __version__, **values}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def file_digest(*paths: Path) -> str:
    """16 hex digits of SHA-256 over the files' bytes (content, not path)."""
    digest = hashlib.sha256()
    for path in paths:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()[:16]


@dataclass(frozen=True)
class Provenance:
    """What a stage file was made from; ``inputs`` maps a stage name to its file's fingerprint."""

    stage: str
    settings: dict[str, Any]
    inputs: dict[str, str] = field(default_factory=dict)
    fingerprint: str = ""
    dgcloc: str = __version__

    @classmethod
    def create(cls, stage: str, settings: Mapping[str, Any],
               inputs: Mapping[str, str] | None = None) -> Provenance:
        settings = json.loads(json.dumps(dict(settings), sort_keys=True, default=str))
        inputs = dict(inputs or {})
        return cls(stage, settings, inputs,
                   fingerprint(stage=stage, settings=settings, inputs=inputs))

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str, path: Path) -> Provenance:
        try:
            data = json.loads(text)
            prov = cls(str(data["stage"]), dict(data["settings"]), dict(data["inputs"]),
                       str(data["fingerprint"]), str(data.get("dgcloc", "")))
        except (ValueError, KeyError, TypeError):
            raise DgclocError("corrupt provenance record (rebuild the file)", path) from None
        return prov


def write_h5(fd: h5py.File, provenance: Provenance) -> None:
    fd.attrs[H5_ATTRIBUTE] = provenance.to_json()


def read_h5(fd: h5py.File, path: Path, stage: str) -> Provenance:
    """The provenance of an open stage file, which must have been made by ``stage``."""
    text = fd.attrs.get(H5_ATTRIBUTE)
    if text is None:
        raise DgclocError(
            f"no dgcloc provenance record (made by an older dgcloc or another tool): "
            f"rebuild it with `{STAGE_COMMANDS[stage]}`", path)
    prov = Provenance.from_json(text.decode() if isinstance(text, bytes) else str(text), path)
    if prov.stage != stage:
        raise DgclocError(f"this is a {prov.stage} file, not a {stage} file", path)
    return prov


def read_h5_file(path: Path, stage: str) -> Provenance:
    with open_h5(path, "r") as fd:
        return read_h5(fd, Path(path), stage)


def existing_fingerprint(path: Path, stage: str) -> str | None:
    """The fingerprint of an existing stage file; None when absent, unreadable or unrecorded
    (reuse decisions: such a file is simply rebuilt)."""
    if not Path(path).exists():
        return None
    try:
        return read_h5_file(path, stage).fingerprint
    except DgclocError:
        return None


def require_input(consumer: Provenance, consumer_path: Path, stage: str,
                  source: Provenance, source_path: Path) -> None:
    """Refuse ``source`` unless ``consumer`` was made from exactly that stage file."""
    made_from = consumer.inputs.get(stage)
    if made_from != source.fingerprint:
        raise DgclocError(
            f"{consumer_path} was made from another {stage} file than {source_path} "
            f"(fingerprint {made_from} vs {source.fingerprint}): use the files of one run, "
            f"or rebuild {Path(consumer_path).name} from {Path(source_path).name}")


def _flatten(values: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, Mapping):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def describe_change(old: Mapping[str, Any], new: Mapping[str, Any], limit: int = 3) -> str:
    """The settings that differ, as ``name old → new`` (empty when they are the same)."""
    a, b = _flatten(old), _flatten(new)
    changed = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
    parts = [f"{k} {_short(a.get(k))} → {_short(b.get(k))}" for k in changed[:limit]]
    if len(changed) > limit:
        parts.append(f"{len(changed) - limit} more")
    return ", ".join(parts)


def _short(value: Any) -> str:
    text = json.dumps(value, default=str) if not isinstance(value, str) else value
    return text if len(text) <= 60 else text[:57] + "..."
