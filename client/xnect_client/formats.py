"""The motion formats a clip result comes in, by ``--out`` suffix: the server's table
(``xnect.export.formats``), written out again because the SDK imports nothing of the server's
(a test keeps the two equal).

A result is asked for with ``?format=`` (``FORMATS``); ``RIGS`` are the bone-name presets a
BVH, GLB or FBX may be written on (``?rig=``).
"""

from __future__ import annotations

from pathlib import Path

FORMATS = ("jsonl", "bvh", "glb", "vrma", "fbx")
SUFFIXES = {
    ".jsonl": "jsonl", ".json": "jsonl", ".ndjson": "jsonl", ".bvh": "bvh", ".zip": "bvh",
    ".glb": "glb", ".vrma": "vrma", ".fbx": "fbx",
}  # fmt: skip
RIGS = ("xnect", "mixamo", "unity", "vrm", "rigify", "ue5")
ACCEPTED = ".jsonl, .json, .ndjson (JSON lines), .bvh or .zip (BVH), .glb, .vrma, .fbx"


def format_of(out: str | Path) -> str:
    """The format a result file's suffix asks for; ValueError (one line, naming the accepted
    suffixes) for any other."""
    suffix = Path(out).suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(f"--out {out}: unknown suffix {suffix or '(none)'!r}; expected {ACCEPTED}")
    return SUFFIXES[suffix]
