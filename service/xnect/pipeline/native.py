"""The XNect native per-frame pipeline: Stage I (SelecSLS, ONNX) → PAF association → Stage II.

Runtime side only (ONNX Runtime + numpy). A model folder is what ``xnect train distill`` (or
``xnect.training.export.write_model_dir``) writes: ``stage1.onnx``, ``stage2.onnx`` and
``native.json``. Stage I runs once per frame whatever the number of people; Stage II runs once
per batch of frames over all people found (paper Section 4).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from xnect.pipeline.association import (
    AssociationParams,
    People,
    associate,
    cell_to_px,
    stage2_input,
)
from xnect.pipeline.schedule import ProposalPlan
from xnect.pipeline.types import FramePoses, StageClock, StageTimings
from xnect.skeleton import JOINT_NAMES, NUM_JOINTS
from xnect.training.joints import JointTree

MANIFEST = "native.json"


@dataclass(frozen=True)
class NativeOptions:
    """long_side: network input long side in pixels (0: the model's own); threads: ONNX Runtime
    intra-op threads (0 = runtime default); association: grouping thresholds (None: the
    model's own from its manifest, else the defaults)."""

    long_side: int = 0
    threads: int = 0
    providers: tuple[str, ...] = ("CPUExecutionProvider",)
    association: AssociationParams | None = None

    def __post_init__(self) -> None:
        if self.long_side and (self.long_side < 64 or self.long_side % 16):
            raise ValueError(
                f"long_side: expected a multiple of 16 of at least 64, got {self.long_side}"
            )


def letterbox_input(frame: np.ndarray, long_side: int) -> tuple[np.ndarray, float]:
    """BGR uint8 (H, W, 3) → network input (3, h, w) float32 0..255 with h, w multiples of 16:
    scaled so the long side is ``long_side``, padded at the bottom/right. Returns the input and
    the scale (input pixels per frame pixel)."""
    h, w = frame.shape[:2]
    s = long_side / max(h, w)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    pw, ph = -(-nw // 16) * 16, -(-nh // 16) * 16
    out = np.zeros((ph, pw, 3), np.float32)
    out[:nh, :nw] = cv2.resize(frame, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else
                               cv2.INTER_LINEAR)  # fmt: skip
    return np.ascontiguousarray(out.transpose(2, 0, 1)), s


def to_frame_poses(
    people: People,
    pose_3d: np.ndarray,
    tree: JointTree,
    out_index: np.ndarray,
    stride: int,
    scale: float,
    width: int,
    height: int,
) -> FramePoses:
    """One frame's people in the project skeleton's joint order.

    people: P grouped people (map cells); pose_3d (P, J_out, 3) Stage II output (metres,
    root-relative); out_index (J_out,) their places in the skeleton. 2D joints the Stage I joint
    set lacks are left at (0, 0) with confidence 0; 3D joints Stage II does not output are 0."""
    p = len(people)
    idx = np.asarray([JOINT_NAMES.index(n) for n in tree.names])
    xy_px = cell_to_px(people.xy, stride) / scale
    joints_2d = np.zeros((p, NUM_JOINTS, 2), np.float32)
    conf = np.zeros((p, NUM_JOINTS), np.float32)
    joints_2d[:, idx] = np.where(people.visible[..., None], xy_px, 0.0)
    conf[:, idx] = people.confidence
    joints_3d = np.zeros((p, NUM_JOINTS, 3), np.float32)
    joints_3d[:, out_index] = pose_3d
    big = np.float32(1e9)
    lo = np.where(people.visible[..., None], xy_px, big).min(axis=1)
    hi = np.where(people.visible[..., None], xy_px, -big).max(axis=1)
    margin = 0.1 * (hi - lo).max(axis=1, keepdims=True) if p else np.zeros((0, 1))
    boxes = np.concatenate([lo - margin, hi + margin], axis=1) if p else np.zeros((0, 4))
    boxes = np.clip(boxes, 0, [width, height, width, height])
    return FramePoses(
        joints_2d=joints_2d,
        confidence=conf,
        joints_3d=joints_3d,
        boxes=boxes.astype(np.float32),
        scores=people.scores.astype(np.float32),
        width=width,
        height=height,
    )


class NativeEstimator:
    """Stage I once per frame (frames of one input size batched), association per frame,
    Stage II once over all people of all frames."""

    def __init__(
        self,
        stage1: ort.InferenceSession,
        stage2: ort.InferenceSession,
        tree: JointTree,
        out_joints: tuple[str, ...],
        stride: int = 8,
        long_side: int = 512,
        options: NativeOptions = NativeOptions(),
    ) -> None:
        unknown = [n for n in out_joints if n not in JOINT_NAMES]
        if unknown:
            raise ValueError(f"out_joints: {unknown} are not joints of the project skeleton")
        self.stage1 = stage1
        self.stage2 = stage2
        self.tree = tree
        self.out_index = np.asarray([JOINT_NAMES.index(n) for n in out_joints])
        self.stride = stride
        self.long_side = options.long_side or long_side
        self.options = options
        self.association = options.association or AssociationParams()

    def stage1_maps(self, batch: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3, H, W) float32 → heatmaps (N, J, H/8, W/8), pafs, locmaps."""
        heat, paf, loc = self.stage1.run(None, {"image": batch})
        return heat, paf, loc

    def estimate(
        self,
        frames: Sequence[np.ndarray],
        timings: StageTimings | None = None,
        priors: Sequence[np.ndarray | None] | None = None,
        plans: Sequence[ProposalPlan] | None = None,
    ) -> list[FramePoses]:
        """frames: BGR uint8 (H, W, 3) of any sizes. One FramePoses per frame. priors (the
        previous frame's regions) and plans are not needed: Stage I sees every person in one
        pass on every frame."""
        for i, f in enumerate(frames):
            if f.ndim != 3 or f.shape[2] != 3 or f.dtype != np.uint8:
                raise ValueError(
                    f"frames[{i}]: expected a (H, W, 3) uint8 BGR image, got {f.shape} {f.dtype}"
                )
        clock = StageClock(timings)
        inputs = [letterbox_input(f, self.long_side) for f in frames]
        maps: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = [None] * len(frames)  # type: ignore[list-item]
        by_shape: dict[tuple[int, ...], list[int]] = {}
        for i, (x, _) in enumerate(inputs):
            by_shape.setdefault(x.shape, []).append(i)
        clock.lap("preprocess")
        for members in by_shape.values():
            heat, paf, loc = self.stage1_maps(np.stack([inputs[i][0] for i in members]))
            for k, i in enumerate(members):
                maps[i] = (heat[k], paf[k], loc[k])
        clock.lap("stage1")
        people = [
            associate(h, p, lm, self.tree.bones, self.tree.neck, self.association)
            for h, p, lm in maps
        ]
        clock.lap("association")
        counts = [len(p) for p in people]
        if sum(counts):
            s = np.concatenate([
                stage2_input(p.xy, p.confidence, p.encodings, p.visible, self.tree.neck)
                for p in people
            ])  # fmt: skip
            (pose,) = self.stage2.run(None, {"s": s})
        else:
            pose = np.zeros((0, len(self.out_index), 3), np.float32)
        clock.lap("stage2")
        out, start = [], 0
        for f, p, (_, scale), n in zip(frames, people, inputs, counts, strict=True):
            out.append(
                to_frame_poses(
                    p,
                    pose[start : start + n],
                    self.tree,
                    self.out_index,
                    self.stride,
                    scale,
                    f.shape[1],
                    f.shape[0],
                )
            )
            start += n
        clock.lap("skeleton")
        return out


def _session(path: Path, options: NativeOptions) -> ort.InferenceSession:
    if not path.is_file():
        raise FileNotFoundError(f"native model: {path} is missing (run `xnect train distill`)")
    so = ort.SessionOptions()
    if options.threads:
        so.intra_op_num_threads = options.threads
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    available = set(ort.get_available_providers())
    providers = [p for p in options.providers if p in available] or ["CPUExecutionProvider"]
    return ort.InferenceSession(str(path), sess_options=so, providers=providers)


def is_native_model_dir(path: Path | str) -> bool:
    return (Path(path) / MANIFEST).is_file()


def load_native_estimator(
    model_dir: Path | str, options: NativeOptions = NativeOptions()
) -> NativeEstimator:
    """Load a native model folder (stage1.onnx, stage2.onnx, native.json)."""
    model_dir = Path(model_dir)
    manifest_path = model_dir / MANIFEST
    if not manifest_path.is_file():
        raise FileNotFoundError(
            f"model_dir: {model_dir} has no {MANIFEST}; expected a folder written by "
            "`xnect train distill --out DIR`"
        )
    manifest = json.loads(manifest_path.read_text())
    if manifest.get("family") != "xnect-native":
        raise ValueError(f"{manifest_path}: family {manifest.get('family')!r}, "
                         "expected 'xnect-native'")  # fmt: skip
    tree = JointTree.from_json(manifest["tree"])
    if options.association is None and isinstance(manifest.get("association"), dict):
        options = replace(options, association=AssociationParams(**manifest["association"]))
    return NativeEstimator(
        _session(model_dir / "stage1.onnx", options),
        _session(model_dir / "stage2.onnx", options),
        tree,
        tuple(manifest["out_joints"]),
        stride=int(manifest.get("stride", 8)),
        long_side=int(manifest.get("input_long_side", 512)),
        options=options,
    )
