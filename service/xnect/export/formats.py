"""The motion formats and the one way to write each: ``format_for`` (which format an output
asks for) and ``write_motion`` (the people's motion in it), for ``xnect process``, the clip
results over REST and ``xnect-client upload`` alike.

Formats (``FORMATS``), by ``--out`` suffix (``SUFFIXES``):

- ``jsonl`` (``.jsonl``, ``.json``, ``.ndjson``): one FrameResult per frame, written frame by
  frame by its producer (not here: it is not made from ``PersonMotion``);
- ``bvh``: ``.bvh`` one file (``NAME_person_<id>.bvh`` per person when several), ``.zip`` a zip
  of ``person_<id>.bvh`` and ``index.json``, a folder (an existing one, a trailing ``/`` or no
  suffix) the same files in it; rig ``xnect`` unless chosen (``export.bvh``);
- ``glb``: every person an animated, skinned armature (``export.gltf``), or, with a
  ``character``, that character's GLB driven by the motion (``export.retarget``);
- ``vrma``: one person's VRM animation (``export.vrma``; by default the one seen longest);
- ``fbx``: the GLB through Blender's FBX exporter (``export.fbx``).

Every file is written to ``<name>.partial`` and renamed when complete (``xnect.files``).
Errors are one line (``ExportError``, a ValueError): an unknown suffix, a format that
disagrees with the suffix, nobody tracked, an unknown person, FBX without Blender.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from xnect.export.rigs import DEFAULT_RIG, Rig
from xnect.files import atomic_path

if TYPE_CHECKING:  # (the motion module imports Stage III: the CLI's parser reads FORMATS)
    from xnect.export.motion import PersonMotion

Format = Literal["jsonl", "bvh", "glb", "vrma", "fbx"]
FORMATS: tuple[Format, ...] = ("jsonl", "bvh", "glb", "vrma", "fbx")
SUFFIXES: dict[str, Format] = {
    ".jsonl": "jsonl", ".json": "jsonl", ".ndjson": "jsonl", ".bvh": "bvh", ".zip": "bvh",
    ".glb": "glb", ".vrma": "vrma", ".fbx": "fbx",
}  # fmt: skip
"""``--out`` suffix → format (a folder is ``bvh`` too)."""
ACCEPTED = ".jsonl, .json, .ndjson (JSON lines), .bvh, .zip or a folder (BVH), .glb, .vrma, .fbx"
MEDIA_TYPES: dict[str, str] = {
    "jsonl": "application/x-ndjson", "bvh": "application/octet-stream",
    "zip": "application/zip", "glb": "model/gltf-binary", "vrma": "application/octet-stream",
    "fbx": "application/octet-stream",
}  # fmt: skip
"""Content types of the answers (``zip``: several BVH files)."""


class ExportError(ValueError):
    """A motion file that cannot be written as asked; the message is one line saying why."""


def is_folder(out: str | Path) -> bool:
    """Whether ``out`` names a folder: an existing one, a trailing separator, or no suffix."""
    text = str(out)
    return Path(out).is_dir() or text.endswith(("/", os.sep)) or not Path(text).suffix


def format_for(out: str | Path | None, fmt: str | None) -> Format:
    """The format an output asks for: ``fmt`` (``--format``) or ``out``'s suffix (module doc).
    ``out`` None or ``-`` is stdout: JSON lines only. ExportError (one line, naming the
    accepted suffixes) for an unknown format or suffix, or a format the suffix contradicts."""
    if fmt is not None and fmt not in FORMATS:
        raise ExportError(f"--format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    if out is None or str(out) == "-":
        if fmt not in (None, "jsonl"):
            raise ExportError(f"--format {fmt} writes a file: give --out (accepted: {ACCEPTED})")
        return "jsonl"
    if is_folder(out):
        found: Format = "bvh"
        what = "a folder"
    else:
        suffix = Path(out).suffix.lower()
        if suffix not in SUFFIXES:
            raise ExportError(f"--out {out}: unknown suffix {suffix!r}; expected {ACCEPTED}")
        found, what = SUFFIXES[suffix], suffix
    if fmt is not None and fmt != found:
        raise ExportError(
            f"--format {fmt} --out {out}: {what} is {found}; give --out with a suffix for "
            f"{fmt} (accepted: {ACCEPTED}) or leave --format out"
        )
    return found


def fbx_available() -> str | None:
    """None when FBX can be written here (Blender and its glTF add-on's numpy), else the
    one-line reason naming what to install (``export.fbx``)."""
    from xnect.export.fbx import blender_problem

    return blender_problem()


def select_people(motions: Sequence[PersonMotion], person: int | None) -> list[PersonMotion]:
    """All the people (``person`` None), or the one with that id; ExportError naming the ids
    there are."""
    if person is None:
        return list(motions)
    chosen = [m for m in motions if m.id == person]
    if not chosen:
        ids = ", ".join(str(m.id) for m in motions) or "none"
        raise ExportError(f"person {person}: not tracked (people: {ids})")
    return chosen


def _nobody(min_seconds: float) -> ExportError:
    if min_seconds > 0:
        return ExportError(f"no person was tracked for at least {min_seconds:g} s")
    return ExportError("no person was tracked")


def _write_bytes(path: Path, data: bytes) -> Path:
    with atomic_path(path) as part:
        part.write_bytes(data)
    return path


def write_motion(
    fmt: str,
    motions: Sequence[PersonMotion],
    out: Path,
    *,
    rig: Rig | None = None,
    character: bytes | None = None,
    character_name: str = "",
    bone_map: dict[str, str] | None = None,
    person: int | None = None,
    min_seconds: float = 0.0,
) -> list[Path]:
    """The people's motion (``people_motions``) as ``fmt`` at ``out`` (module doc); returns
    the files written. person: that id only (a VRMA or a character takes the person seen
    longest unless told). rig: the bone names (default ``xnect`` for BVH, ``DEFAULT_RIG`` for
    GLB and FBX; VRMA has its own). character: a humanoid character's GLB (or VRM) to drive
    instead of our armature (``glb`` and ``fbx``; ``character_name`` for messages,
    ``bone_map`` its bone names where they are not found by themselves). min_seconds: the
    span the people were kept for, for the message when none was. ExportError (one line) when
    it cannot be written; nothing is left half-written."""
    if fmt not in FORMATS:
        raise ExportError(f"format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "jsonl":
        raise ExportError("JSON lines are written frame by frame (FrameResult), not from motions")
    if character is not None and fmt not in ("glb", "fbx"):
        raise ExportError(f"a character is written as .glb or .fbx, not {fmt}")
    if not motions:
        raise _nobody(min_seconds)
    people = select_people(motions, person)
    out = Path(out)
    if fmt == "bvh":
        return _write_bvh(people, out, rig, min_seconds)
    if fmt == "vrma":
        if rig not in (None, "vrm"):
            raise ExportError(f"rig {rig}: a VRMA names VRM humanoid bones; no rig to choose")
        from xnect.export.vrma import pick_person, vrma_bytes

        return [_write_bytes(out, vrma_bytes(pick_person(people, person)))]
    if character is not None:
        from xnect.export.retarget import retarget_glb

        try:  # ValueError naming the bones the character lacks, or a bad bone map
            glb = retarget_glb(list(motions), character, character_name or "character",
                               bone_map=bone_map, person=person)  # fmt: skip
        except ValueError as exc:
            raise ExportError(str(exc)) from exc
    else:
        from xnect.export.gltf import glb_bytes

        glb = glb_bytes(people, rig or DEFAULT_RIG)
    if fmt == "glb":
        return [_write_bytes(out, glb)]
    from xnect.export.fbx import glb_to_fbx

    return [glb_to_fbx(glb, out, people[0].fps)]


def _write_bvh(
    people: list[PersonMotion], out: Path, rig: Rig | None, min_seconds: float
) -> list[Path]:
    from xnect.export import bvh

    rig = rig or bvh.BVH_RIG
    if is_folder(out):
        return [*bvh.write_bvh_folder(people, out, rig, min_seconds=min_seconds).values(),
                out / bvh.INDEX_NAME]  # fmt: skip
    suffix = out.suffix.lower()
    if suffix == ".zip":
        return [bvh.write_bvh_zip(people, out, rig, min_seconds=min_seconds)]
    if suffix != ".bvh":
        raise ExportError(f"--out {out}: BVH is written to a .bvh, a .zip or a folder")
    if len(people) == 1:
        return [bvh.write_bvh_file(people[0], out, rig)]
    return [bvh.write_bvh_file(m, out.with_name(f"{out.stem}_person_{m.id}.bvh"), rig)
            for m in people]  # fmt: skip


_FIELDS = ("rest_offsets", "root_positions", "rotations", "seen", "world_joints")


def save_motions(motions: Sequence[PersonMotion], path: Path, durable: bool = False) -> Path:
    """The people's motions as one ``.npz`` (what a clip job keeps to write any format later),
    written atomically (``durable``: synced to disk)."""
    arrays: dict[str, Any] = {"count": np.array(len(motions))}
    for k, m in enumerate(motions):
        arrays.update({f"p{k}_id": np.array(m.id), f"p{k}_first_frame": np.array(m.first_frame),
                       f"p{k}_fps": np.array(m.fps)})  # fmt: skip
        arrays.update({f"p{k}_{name}": getattr(m, name) for name in _FIELDS})
        if m.contacts is not None:
            arrays[f"p{k}_contacts"] = m.contacts
    with atomic_path(path, durable=durable) as part, part.open("wb") as fh:
        np.savez_compressed(fh, **arrays)
    return path


def load_motions(path: Path) -> list[PersonMotion]:
    """``save_motions``' file → the motions (each checks its shapes)."""
    from xnect.export.motion import PersonMotion

    with np.load(path, allow_pickle=False) as z:
        out = []
        for k in range(int(z["count"])):
            contacts = z[f"p{k}_contacts"] if f"p{k}_contacts" in z.files else None
            out.append(PersonMotion(
                id=int(z[f"p{k}_id"]), first_frame=int(z[f"p{k}_first_frame"]),
                fps=float(z[f"p{k}_fps"]), contacts=contacts,
                **{name: z[f"p{k}_{name}"] for name in _FIELDS},
            ))  # fmt: skip
    return out
