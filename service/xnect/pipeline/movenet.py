"""MoveNet MultiPose Lightning: whole-frame, bottom-up 2D poses of up to 6 people (COCO-17).

The ONNX model is the TFJS graph converted by ``xnect_models.convert.tfjs`` including
MoveNet's own decoding: input ``input:0`` int32 RGB (1, H, W, 3) with H, W multiples of 32,
output ``Identity:0`` (1, 6, 56) = 6 people × (17 × (y, x, score), ymin, xmin, ymax, xmax,
person score), normalised to [0, 1] of the input. The graph's decoding is written for batch 1:
one frame per call.

Pre-processing is a letterbox: BGR→RGB, resize keeping the aspect ratio so that the long side
is ``long_side`` px, pad right/bottom with zeros to multiples of 32. ``Letterbox`` maps the
model's normalised coordinates back to frame pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import onnxruntime as ort

from xnect.pipeline.accel import shrink_arena

NUM_KEYPOINTS = 17
MAX_PEOPLE = 6
STRIDE = 32
DEFAULT_LONG_SIDE = 256
# Person-score threshold, from ../shared/data/coco (long side 256): every person matched at
# OKS ≥ 0.5 scores ≥ 0.236, every other slot ≤ 0.165 (the best of those, 0.165, is a real but
# badly localised person; the rest ≤ 0.053); 0.2 sits in that gap.
DEFAULT_MIN_PERSON_SCORE = 0.2


@dataclass(frozen=True)
class Letterbox:
    """Frame → model input geometry.

    scale: input pixels per frame pixel (nominal, same for x and y; ``scale_xy`` gives the
    actual ratios after rounding the resized size to whole pixels); input_width/input_height:
    padded model input size in pixels (multiples of 32); frame_width/frame_height: frame size in
    pixels. The resized frame sits at the top-left corner of the input, padding right/bottom.
    """

    scale: float
    input_width: int
    input_height: int
    frame_width: int
    frame_height: int

    def __post_init__(self) -> None:
        if not self.scale > 0:
            raise ValueError(f"Letterbox.scale: expected > 0, got {self.scale}")
        for name in ("input_width", "input_height", "frame_width", "frame_height"):
            if getattr(self, name) <= 0:
                raise ValueError(f"Letterbox.{name}: expected > 0, got {getattr(self, name)}")

    @property
    def resized_width(self) -> int:
        return max(1, min(self.input_width, round(self.frame_width * self.scale)))

    @property
    def resized_height(self) -> int:
        return max(1, min(self.input_height, round(self.frame_height * self.scale)))

    @property
    def scale_xy(self) -> tuple[float, float]:
        """Actual input px per frame px along x and y (the resized size is rounded)."""
        return self.resized_width / self.frame_width, self.resized_height / self.frame_height


def letterbox_geometry(
    frame_width: int, frame_height: int, long_side: int = DEFAULT_LONG_SIDE, multiple: int = STRIDE
) -> Letterbox:
    """Geometry that scales the frame's long side to ``long_side`` px, padded to ``multiple``."""
    if frame_width <= 0 or frame_height <= 0:
        raise ValueError(
            f"frame size: expected positive width and height, got {frame_width}x{frame_height}"
        )
    if long_side <= 0 or long_side % multiple:
        raise ValueError(f"long_side: expected a positive multiple of {multiple}, got {long_side}")
    scale = long_side / max(frame_width, frame_height)
    rw = max(1, round(frame_width * scale))
    rh = max(1, round(frame_height * scale))
    return Letterbox(
        scale=scale,
        input_width=multiple * math.ceil(rw / multiple),
        input_height=multiple * math.ceil(rh / multiple),
        frame_width=frame_width,
        frame_height=frame_height,
    )


def letterbox_image(frame_bgr: np.ndarray, box: Letterbox) -> np.ndarray:
    """BGR uint8 (H, W, 3) frame → RGB int32 model input (1, input_height, input_width, 3)."""
    if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3 or frame_bgr.dtype != np.uint8:
        raise ValueError(
            f"frame: expected a (H, W, 3) uint8 BGR image, got {frame_bgr.shape} {frame_bgr.dtype}"
        )
    if frame_bgr.shape[:2] != (box.frame_height, box.frame_width):
        raise ValueError(
            f"frame: expected {box.frame_width}x{box.frame_height} px, "
            f"got {frame_bgr.shape[1]}x{frame_bgr.shape[0]}"
        )
    rw, rh = box.resized_width, box.resized_height
    interp = cv2.INTER_AREA if box.scale < 1.0 else cv2.INTER_LINEAR
    resized = cv2.resize(frame_bgr, (rw, rh), interpolation=interp)
    out = np.zeros((1, box.input_height, box.input_width, 3), np.int32)
    out[0, :rh, :rw] = resized[:, :, ::-1]
    return out


def normalised_to_frame(points_yx: np.ndarray, box: Letterbox) -> np.ndarray:
    """Model coordinates (..., 2) as (y, x) in [0, 1] of the input → frame pixels (..., 2) x, y."""
    points_yx = np.asarray(points_yx, dtype=np.float64)
    if points_yx.shape[-1:] != (2,):
        raise ValueError(f"points_yx: expected shape (..., 2), got {points_yx.shape}")
    sx, sy = box.scale_xy
    x = points_yx[..., 1] * box.input_width / sx
    y = points_yx[..., 0] * box.input_height / sy
    return np.stack([x, y], axis=-1)


def frame_to_normalised(points_xy: np.ndarray, box: Letterbox) -> np.ndarray:
    """Inverse of ``normalised_to_frame``: frame pixels (..., 2) x, y → (y, x) in [0, 1]."""
    points_xy = np.asarray(points_xy, dtype=np.float64)
    if points_xy.shape[-1:] != (2,):
        raise ValueError(f"points_xy: expected shape (..., 2), got {points_xy.shape}")
    sx, sy = box.scale_xy
    y = points_xy[..., 1] * sy / box.input_height
    x = points_xy[..., 0] * sx / box.input_width
    return np.stack([y, x], axis=-1)


@dataclass(frozen=True)
class MoveNetPeople:
    """People found in one frame, P ≤ 6, COCO-17 keypoint order.

    keypoints:     (P, 17, 2) float32, frame pixels (x right, y down).
    scores:        (P, 17) float32 keypoint confidence in [0, 1].
    boxes:         (P, 4) float32 x0, y0, x1, y1 frame pixels, clipped to the frame.
    person_scores: (P,) float32 in [0, 1], descending.
    """

    keypoints: np.ndarray
    scores: np.ndarray
    boxes: np.ndarray
    person_scores: np.ndarray

    def __post_init__(self) -> None:
        p = self.person_scores.shape[0] if self.person_scores.ndim == 1 else -1
        expected = {
            "keypoints": (p, NUM_KEYPOINTS, 2),
            "scores": (p, NUM_KEYPOINTS),
            "boxes": (p, 4),
            "person_scores": (p,),
        }
        for name, shape in expected.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"MoveNetPeople.{name}: expected shape {shape}, got {got}")

    def __len__(self) -> int:
        return int(self.person_scores.shape[0])

    @classmethod
    def empty(cls) -> MoveNetPeople:
        return cls(
            keypoints=np.zeros((0, NUM_KEYPOINTS, 2), np.float32),
            scores=np.zeros((0, NUM_KEYPOINTS), np.float32),
            boxes=np.zeros((0, 4), np.float32),
            person_scores=np.zeros((0,), np.float32),
        )


def decode_output(raw: np.ndarray, box: Letterbox, min_person_score: float) -> MoveNetPeople:
    """MoveNet output (1, 6, 56) or (6, 56) → people scoring ≥ min_person_score, in pixels.

    Rows are sorted by descending person score (stable, so ties keep the model's order).
    """
    raw = np.asarray(raw, dtype=np.float64)
    if raw.ndim == 3 and raw.shape[0] == 1:
        raw = raw[0]
    if raw.ndim != 2 or raw.shape[1] != 3 * NUM_KEYPOINTS + 5:
        raise ValueError(f"raw: expected shape (1, N, 56) or (N, 56), got {raw.shape}")
    person = raw[:, 55]
    order = np.argsort(-person, kind="stable")
    order = order[person[order] >= min_person_score]
    raw = raw[order]
    kp = raw[:, : 3 * NUM_KEYPOINTS].reshape(-1, NUM_KEYPOINTS, 3)
    keypoints = normalised_to_frame(kp[..., :2], box)
    corners = normalised_to_frame(raw[:, 51:55].reshape(-1, 2, 2), box).reshape(-1, 4)
    limits = np.array([box.frame_width, box.frame_height] * 2, dtype=np.float64)
    boxes = np.clip(corners, 0.0, limits)
    return MoveNetPeople(
        keypoints=keypoints.astype(np.float32),
        scores=kp[..., 2].astype(np.float32),
        boxes=boxes.astype(np.float32),
        person_scores=raw[:, 55].astype(np.float32),
    )


class MoveNetMultiPose:
    """Whole-frame multi-person 2D keypoints from the converted MoveNet MultiPose ONNX model.

    session: an onnxruntime session of ``movenet_multipose.onnx``; long_side: model input size
    of the frame's long side in pixels (a multiple of 32); min_person_score: people scoring
    below it are dropped.
    """

    def __init__(
        self,
        session: ort.InferenceSession,
        long_side: int = DEFAULT_LONG_SIDE,
        min_person_score: float = DEFAULT_MIN_PERSON_SCORE,
    ) -> None:
        if long_side <= 0 or long_side % STRIDE:
            raise ValueError(
                f"long_side: expected a positive multiple of {STRIDE}, got {long_side}"
            )
        if not 0.0 <= min_person_score <= 1.0:
            raise ValueError(
                f"min_person_score: expected a value in [0, 1], got {min_person_score}"
            )
        inputs, outputs = session.get_inputs(), session.get_outputs()
        if len(inputs) != 1 or inputs[0].type != "tensor(int32)" or len(inputs[0].shape) != 4:
            got = [(i.name, i.type, i.shape) for i in inputs]
            raise ValueError(f"session: expected one int32 (N, H, W, 3) input, got {got}")
        if len(outputs) != 1:
            got_out = [(o.name, o.shape) for o in outputs]
            raise ValueError(f"session: expected one (1, 6, 56) output, got {got_out}")
        self.session = session
        self.long_side = long_side
        self.min_person_score = min_person_score
        self._input = inputs[0].name
        self._output = outputs[0].name

    def release_memory(self) -> None:
        """Hand the runtime's unused memory back (``accel.shrink_arena``)."""
        shrink_arena(self.session, {self._input: np.zeros((1, STRIDE, STRIDE, 3), np.int32)})

    def run_raw(
        self, frame_bgr: np.ndarray, long_side: int | None = None
    ) -> tuple[np.ndarray, Letterbox]:
        """The model's raw (1, 6, 56) output for one frame and the letterbox used (input long
        side ``long_side`` px, default the detector's)."""
        if frame_bgr.ndim != 3:
            raise ValueError(f"frame: expected a (H, W, 3) uint8 BGR image, got {frame_bgr.shape}")
        side = self.long_side if long_side is None else long_side
        box = letterbox_geometry(frame_bgr.shape[1], frame_bgr.shape[0], side)
        x = letterbox_image(frame_bgr, box)
        (raw,) = self.session.run([self._output], {self._input: x})
        return np.asarray(raw), box

    def detect(
        self,
        frame_bgr: np.ndarray,
        long_side: int | None = None,
        min_person_score: float | None = None,
    ) -> MoveNetPeople:
        """People in one BGR uint8 (H, W, 3) frame of any size; P = 0 when nobody is found.
        long_side / min_person_score: this call's input size and threshold (default: the
        detector's)."""
        raw, box = self.run_raw(frame_bgr, long_side)
        score = self.min_person_score if min_person_score is None else min_person_score
        return decode_output(raw, box, score)
