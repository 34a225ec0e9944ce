"""BlazePose GHUM 3D landmarks, batched over people.

1. ``rois_from_keypoints``: a rotated square region per person from COCO-17 keypoints, built the
   way MediaPipe's pose pipeline builds its landmark region (``pose_detection_to_roi``):
   alignment points hip centre → full-body point, rotation so that the body is upright (target
   angle 90°), a square whose side is the full-body circle's diameter times 1.25.
2. ``crop_rois``: the 256 × 256 RGB crops (``cv2.warpAffine``, zero border) and their affines.
3. ``BlazePoseLandmarker.landmark`` (regions of frames) or ``run`` (crops): batched ONNX calls,
   landmarks mapped back to the frame.
4. ``landmarks_to_skeleton``: the 33 landmarks onto the project skeleton (``xnect.skeleton``).

Pixel coordinates use the pixel-centre convention (pixel (0, 0) is centred at 0.0); the model's
crop coordinates are edge-based (0 to 256) and are shifted by half a pixel when mapped back.
Frame/camera axes: x right, y down, z forward. Rotations are in radians, positive turning the
crop's up direction from the frame's up direction towards the frame's right (clockwise on the
screen).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields

import cv2
import numpy as np
import onnxruntime as ort

from xnect.pipeline.accel import shrink_arena
from xnect.skeleton import JOINT_NAMES, NUM_JOINTS, REST_OFFSETS

CROP_SIZE = 256
NUM_LANDMARKS = 33  # model outputs 39: 33 body landmarks + 6 auxiliary (ROI) points
NUM_MODEL_LANDMARKS = 39

# MediaPipe pose_detection_to_roi / pose_landmarks_to_roi constants.
ROI_SCALE = 1.25
TARGET_ANGLE = np.pi / 2
# Our stand-in for the detector's full-body circle, from COCO keypoints: the radius is at least
# TORSO_TO_RADIUS × (hip centre → shoulder centre) and at least KEYPOINT_MARGIN × the farthest
# keypoint (keypoints are joint centres; the body extends beyond them: head top, feet, hands).
TORSO_TO_RADIUS = 1.8
KEYPOINT_MARGIN = 1.1
# When the hips (or shoulders) are missing: typical torso length over shoulder width, hip width
# and shoulder-to-face distance (adult proportions).
TORSO_PER_SHOULDER_WIDTH = 1.3
TORSO_PER_HIP_WIDTH = 1.8
TORSO_PER_FACE_DISTANCE = 1.9
MIN_ROI_SIZE = 16.0  # px
BOX_MARGIN = 1.2  # extra margin of the keypoints' box when there is no torso at all

# COCO-17 indices
_C_FACE = np.arange(5)
_C_SHOULDERS = np.array([5, 6])
_C_HIPS = np.array([11, 12])
_C_KNEES = np.array([13, 14])

# BlazePose landmark indices
BLAZEPOSE_NAMES: tuple[str, ...] = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye",
    "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_pinky",
    "right_pinky", "left_index", "right_index", "left_thumb", "right_thumb", "left_hip",
    "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel",
    "right_heel", "left_foot_index", "right_foot_index",
)  # fmt: skip


def normalize_angle(a: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def _check(name: str, arr: np.ndarray, shape: tuple[int | None, ...]) -> None:
    if arr.ndim != len(shape) or any(
        s is not None and a != s for a, s in zip(arr.shape, shape, strict=True)
    ):
        want = tuple("P" if s is None else s for s in shape)
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")


@dataclass(frozen=True)
class Rois:
    """P rotated square person regions in frame pixels.

    center: (P, 2) float64 px (x, y); size: (P,) float64 px, the side of the square;
    rotation: (P,) float64 radians (0 = upright; see the module docstring for the sign).
    """

    center: np.ndarray
    size: np.ndarray
    rotation: np.ndarray

    def __post_init__(self) -> None:
        p = self.size.shape[0] if self.size.ndim == 1 else -1
        _check("Rois.center", self.center, (p, 2))
        _check("Rois.size", self.size, (p,))
        _check("Rois.rotation", self.rotation, (p,))
        if np.any(~np.isfinite(self.size)) or np.any(self.size <= 0):
            raise ValueError(f"Rois.size: expected finite positive sizes, got {self.size}")

    def __len__(self) -> int:
        return int(self.size.shape[0])

    @classmethod
    def empty(cls) -> Rois:
        return cls(np.zeros((0, 2)), np.zeros(0), np.zeros(0))


def _masked_mean(points: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """points (P, K, 2), valid (P, K) bool → mean over valid (P, 2) (NaN where none), any (P,)."""
    n = valid.sum(axis=1)
    s = (points * valid[..., None]).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = s / n[:, None]
    return mean, n > 0


def _pair_distance(points: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """points (P, 2, 2), valid (P, 2) → distance between the pair (P,), 0 where one is missing."""
    d = np.linalg.norm(points[:, 0] - points[:, 1], axis=-1)
    return np.where(valid.all(axis=1), d, 0.0)


def _torso_axis(kp: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each person's body centre (P, 2) px and torso vector (P, 2) px, hip centre → shoulder
    centre, from COCO-17 keypoints (P, 17, 2) where valid (P, 17); a missing end of the torso
    is extrapolated from the other along the body's up direction (shoulders → face, knees →
    hips, else the frame's up) with typical proportions. has_torso (P,): hips or shoulders
    seen (else centre and vector are 0)."""
    hip_c, hip_ok = _masked_mean(kp[:, _C_HIPS], valid[:, _C_HIPS])
    sh_c, sh_ok = _masked_mean(kp[:, _C_SHOULDERS], valid[:, _C_SHOULDERS])
    face_c, face_ok = _masked_mean(kp[:, _C_FACE], valid[:, _C_FACE])
    knee_c, knee_ok = _masked_mean(kp[:, _C_KNEES], valid[:, _C_KNEES])

    # Body "up" direction (unit) where the torso is incomplete: shoulders → face, knees →
    # hips, else the frame's up.
    frame_up = np.array([0.0, -1.0])
    up_face = face_c - sh_c
    up_knee = hip_c - knee_c
    fallback_up = np.where((sh_ok & face_ok)[:, None], up_face, frame_up)
    fallback_up = np.where((~sh_ok & hip_ok & knee_ok)[:, None], up_knee, fallback_up)
    norm = np.linalg.norm(fallback_up, axis=1, keepdims=True)
    fallback_up = np.where(norm > 1e-6, fallback_up / np.maximum(norm, 1e-6), frame_up)

    # Torso length estimates when one end of the torso is missing.
    sw = _pair_distance(kp[:, _C_SHOULDERS], valid[:, _C_SHOULDERS])
    hw = _pair_distance(kp[:, _C_HIPS], valid[:, _C_HIPS])
    face_d = np.where(sh_ok & face_ok, np.linalg.norm(up_face, axis=1), 0.0)
    knee_d = np.where(hip_ok & knee_ok, np.linalg.norm(up_knee, axis=1), 0.0)
    torso_from_shoulders = np.maximum(
        TORSO_PER_SHOULDER_WIDTH * sw, TORSO_PER_FACE_DISTANCE * np.nan_to_num(face_d)
    )
    torso_from_hips = np.maximum(TORSO_PER_HIP_WIDTH * hw, np.nan_to_num(knee_d))

    both = hip_ok & sh_ok
    only_sh = sh_ok & ~hip_ok
    only_hip = hip_ok & ~sh_ok
    center = np.where(both[:, None], hip_c, 0.0)
    up = np.where(both[:, None], sh_c - hip_c, 0.0)
    center = np.where(only_sh[:, None], sh_c - fallback_up * torso_from_shoulders[:, None], center)
    up = np.where(only_sh[:, None], fallback_up * torso_from_shoulders[:, None], up)
    center = np.where(only_hip[:, None], hip_c, center)
    up = np.where(only_hip[:, None], fallback_up * torso_from_hips[:, None], up)
    return center, up, hip_ok | sh_ok


def rois_from_keypoints(
    keypoints: np.ndarray,
    scores: np.ndarray,
    width: int,
    height: int,
    min_score: float = 0.2,
) -> Rois:
    """Person regions from COCO-17 keypoints (MoveNet order), like MediaPipe's pose ROI.

    keypoints: (P, 17, 2) px (x, y) in the frame; scores: (P, 17) in [0, 1]; keypoints scoring
    below ``min_score`` are ignored (all are used for a person with fewer than 2 above it).
    Centre = hip centre; rotation = 90° − angle of the hip → shoulder-centre vector, so that
    the body is upright in the crop; side = 2 × full-body radius × 1.25. Missing hips (or
    shoulders) are extrapolated along the body axis from the other end of the torso, using
    typical body proportions; a person without hips and shoulders gets an upright box around
    its keypoints, and one without any finite keypoint the whole frame (``width`` ×
    ``height`` px). Regions may extend beyond the frame (the crop pads with zeros).
    """
    keypoints = np.asarray(keypoints, dtype=np.float64)
    scores = np.asarray(scores, dtype=np.float64)
    _check("keypoints", keypoints, (None, 17, 2))
    _check("scores", scores, (keypoints.shape[0], 17))
    if width <= 0 or height <= 0:
        raise ValueError(f"width, height: expected positive frame size, got {width}, {height}")
    if len(keypoints) == 0:
        return Rois.empty()
    valid = (scores >= min_score) & np.isfinite(keypoints).all(axis=-1)
    few = valid.sum(axis=1) < 2
    valid[few] = np.isfinite(keypoints[few]).all(axis=-1)
    kp = np.where(valid[..., None], keypoints, 0.0)

    center, up, has_torso = _torso_axis(kp, valid)
    torso = np.linalg.norm(up, axis=1)

    # Full-body radius around the centre.
    dist = np.linalg.norm(kp - center[:, None], axis=-1)
    far = np.where(valid, dist, 0.0).max(axis=1)
    radius = np.maximum(TORSO_TO_RADIUS * torso, KEYPOINT_MARGIN * far)
    rotation = normalize_angle(TARGET_ANGLE - np.arctan2(-up[:, 1], up[:, 0]))
    size = 2.0 * radius * ROI_SCALE

    # No torso at all: an upright box around the keypoints.
    none = (~has_torso | (torso < 1e-6)) & valid.any(axis=1)
    if np.any(none):
        pts = np.where(valid[..., None], kp, np.nan)[none]
        lo, hi = np.nanmin(pts, axis=1), np.nanmax(pts, axis=1)
        center[none] = (lo + hi) / 2
        size[none] = np.max(hi - lo, axis=1) * ROI_SCALE * BOX_MARGIN
        rotation[none] = 0.0
    # No usable keypoint (all NaN): the whole frame.
    blind = ~valid.any(axis=1)
    center[blind] = ((width - 1) / 2, (height - 1) / 2)
    size[blind] = max(width, height)
    rotation[blind] = 0.0
    size = np.maximum(size, MIN_ROI_SIZE)
    return Rois(center=center, size=size, rotation=rotation)


def roi_affines(rois: Rois, size: int = CROP_SIZE) -> np.ndarray:
    """Frame → crop affines (P, 2, 3): crop_px = A @ [x, y, 1] (pixel-centre convention).

    The ROI centre lands on the crop centre ((size − 1) / 2) and the ROI's up direction on the
    crop's up.
    """
    s = size / rois.size  # crop px per frame px
    c, n = np.cos(rois.rotation), np.sin(rois.rotation)
    # crop = s * R(r)^T (p - centre) + (size - 1) / 2, R(r) = [[c, -n], [n, c]]
    lin = np.stack([np.stack([c, n], -1), np.stack([-n, c], -1)], axis=1) * s[:, None, None]
    t = (size - 1) / 2.0 - np.einsum("pij,pj->pi", lin, rois.center)
    return np.concatenate([lin, t[..., None]], axis=2)


def invert_affines(affines: np.ndarray) -> np.ndarray:
    """(P, 2, 3) → (P, 2, 3) inverse affines."""
    _check("affines", affines, (None, 2, 3))
    lin_inv = np.linalg.inv(affines[:, :, :2])
    t = -np.einsum("pij,pj->pi", lin_inv, affines[:, :, 2])
    return np.concatenate([lin_inv, t[..., None]], axis=2)


def apply_affines(affines: np.ndarray, points: np.ndarray) -> np.ndarray:
    """affines (P, 2, 3), points (P, K, 2) → (P, K, 2)."""
    return np.einsum("pij,pkj->pki", affines[:, :, :2], points) + affines[:, None, :, 2]


def crop_rois(
    frame_bgr: np.ndarray, rois: Rois, size: int = CROP_SIZE
) -> tuple[np.ndarray, np.ndarray]:
    """Crops (P, size, size, 3) float32 RGB in [0, 1] and frame → crop affines (P, 2, 3).

    frame_bgr: (H, W, 3) uint8. Outside the frame the crop is 0 (black).
    """
    check_frame(frame_bgr)
    affines = roi_affines(rois, size)
    crops = np.empty((len(rois), size, size, 3), np.float32)
    warp_crops([frame_bgr] * len(rois), affines, crops, np.empty(crops.shape, np.uint8))
    return crops, affines


def check_frame(frame_bgr: np.ndarray) -> None:
    """Raise ValueError unless frame_bgr is a (H, W, 3) uint8 image."""
    if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3 or frame_bgr.dtype != np.uint8:
        raise ValueError(
            f"frame_bgr: expected (H, W, 3) uint8, got {frame_bgr.shape} {frame_bgr.dtype}"
        )


def warp_crops(
    frames_bgr: Sequence[np.ndarray], affines: np.ndarray, out: np.ndarray, pixels: np.ndarray
) -> np.ndarray:
    """Crop k of frames_bgr[k] (H, W, 3) uint8 under affines[k] (P, 2, 3) into out (P, S, S,
    3) float32 RGB in [0, 1], through pixels (P, S, S, 3) uint8 (scratch); returns out. Out
    of the frame the crop is 0 (black). Writing into buffers a caller keeps spares the
    allocation (6 crops: 4.7 MB a frame, ~800 fresh pages and their faults). The frames are
    not checked here (``check_frame``)."""
    size = out.shape[1]
    for i, (frame, a) in enumerate(zip(frames_bgr, affines, strict=True)):
        cv2.warpAffine(
            frame, a, (size, size), dst=pixels[i], flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0),
        )  # fmt: skip
        cv2.cvtColor(pixels[i], cv2.COLOR_BGR2RGB, dst=pixels[i])
    # One contiguous scaling pass (a reversed-channel view costs 5× as much).
    return np.multiply(pixels, np.float32(1.0 / 255.0), out=out)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # overflow-free logistic


@dataclass(frozen=True)
class LandmarkBatch:
    """BlazePose output for P people (33 landmarks each, BlazePose order ``BLAZEPOSE_NAMES``).

    landmarks_2d: (P, 33, 2) frame pixels; z: (P, 33) relative depth in frame pixels (same
    scale as x, origin near the hip centre, larger = farther); visibility, presence: (P, 33)
    in [0, 1]; world: (P, 33, 3) metres, hip-centred, camera axes (x right, y down, z forward;
    the ROI rotation undone); pose_flag: (P,) in [0, 1], the model's "a person is in the crop";
    aux_2d: (P, 6, 2) frame pixels, the model's auxiliary points (hip centre, full-body point,
    …) that MediaPipe uses for the next frame's region.
    """

    landmarks_2d: np.ndarray
    z: np.ndarray
    visibility: np.ndarray
    presence: np.ndarray
    world: np.ndarray
    pose_flag: np.ndarray
    aux_2d: np.ndarray

    def __post_init__(self) -> None:
        p = self.pose_flag.shape[0] if self.pose_flag.ndim == 1 else -1
        n = NUM_LANDMARKS
        for name, shape in {
            "landmarks_2d": (p, n, 2),
            "z": (p, n),
            "visibility": (p, n),
            "presence": (p, n),
            "world": (p, n, 3),
            "pose_flag": (p,),
            "aux_2d": (p, NUM_MODEL_LANDMARKS - n, 2),
        }.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"LandmarkBatch.{name}: expected shape {shape}, got {got}")

    def __len__(self) -> int:
        return int(self.pose_flag.shape[0])

    @classmethod
    def cat(cls, parts: Sequence[LandmarkBatch]) -> LandmarkBatch:
        """The people of several batches, in order, as one batch."""
        return cls(**{f.name: np.concatenate([getattr(b, f.name) for b in parts])
                      for f in fields(cls)})  # fmt: skip

    def take(self, index: np.ndarray) -> LandmarkBatch:
        """The people at ``index`` (K,) int, in that order."""
        return LandmarkBatch(**{f.name: getattr(self, f.name)[index] for f in fields(self)})


def decode_landmarks(
    ld_3d: np.ndarray, world_3d: np.ndarray, pose_flag: np.ndarray, affines: np.ndarray
) -> LandmarkBatch:
    """Raw model outputs → LandmarkBatch.

    ld_3d: (P, 195) = 39 × (x, y, z, visibility logit, presence logit), crop pixels;
    world_3d: (P, 117) = 39 × (x, y, z) metres in the crop's axes; pose_flag: (P, 1) or (P,);
    affines: (P, 2, 3) frame → crop, as from ``crop_rois``.
    """
    p = affines.shape[0]
    _check("ld_3d", ld_3d, (p, NUM_MODEL_LANDMARKS * 5))
    _check("world_3d", world_3d, (p, NUM_MODEL_LANDMARKS * 3))
    ld = ld_3d.reshape(p, NUM_MODEL_LANDMARKS, 5).astype(np.float64)
    world = world_3d.reshape(p, NUM_MODEL_LANDMARKS, 3)[:, :NUM_LANDMARKS].astype(np.float64)
    inv = invert_affines(affines.astype(np.float64))
    xy = apply_affines(inv, ld[:, :, :2] - 0.5)  # edge → centre convention in the crop
    scale = np.sqrt(np.abs(np.linalg.det(inv[:, :, :2])))  # frame px per crop px
    # Rotation of the crop's axes in the frame: columns of the inverse linear part.
    c, n = inv[:, 0, 0] / scale, inv[:, 1, 0] / scale
    wx = c[:, None] * world[..., 0] - n[:, None] * world[..., 1]
    wy = n[:, None] * world[..., 0] + c[:, None] * world[..., 1]
    return LandmarkBatch(
        landmarks_2d=xy[:, :NUM_LANDMARKS],
        z=ld[:, :NUM_LANDMARKS, 2] * scale[:, None],
        visibility=_sigmoid(ld[:, :NUM_LANDMARKS, 3]),
        presence=_sigmoid(ld[:, :NUM_LANDMARKS, 4]),
        world=np.stack([wx, wy, world[..., 2]], axis=-1),
        pose_flag=np.asarray(pose_flag, dtype=np.float64).reshape(p),
        aux_2d=xy[:, NUM_LANDMARKS:],
    )


def rois_from_landmarks(batch: LandmarkBatch) -> Rois:
    """Next-frame regions from the model's own auxiliary points (MediaPipe's tracking ROI).

    As ``pose_landmarks_to_roi``: centre = auxiliary point 0 (hip centre), radius = distance
    to auxiliary point 1 (full-body point), rotation = 90° − angle of that vector, side =
    2 × radius × 1.25. All in frame pixels.
    """
    start, end = batch.aux_2d[:, 0], batch.aux_2d[:, 1]
    v = end - start
    radius = np.linalg.norm(v, axis=1)
    rotation = normalize_angle(TARGET_ANGLE - np.arctan2(-v[:, 1], v[:, 0]))
    size = np.maximum(2.0 * radius * ROI_SCALE, MIN_ROI_SIZE)
    return Rois(center=start.copy(), size=size, rotation=rotation)


class BlazePoseLandmarker:
    """BlazePose GHUM 3D landmarks (converted ONNX, dynamic batch) over a batch of crops.

    session: an ``onnxruntime.InferenceSession`` of ``blazepose_{lite,full,heavy}.onnx`` (input
    ``input_1`` NHWC float32 [N, 256, 256, 3]; outputs ``Identity`` = ld_3d, ``Identity_1`` =
    pose flag, ``Identity_4`` = world landmarks).
    """

    LD_3D, POSE_FLAG, WORLD_3D = "Identity", "Identity_1", "Identity_4"
    # Crops per call: a GPU wants large batches; on a CPU, small ones run faster per crop
    # (each lane's batch stays in the caches): 2 cores, two lanes, 12 crops 46 → 38 ms, 24
    # crops 111 → 87 ms with 2 instead of 16 (2-6 crops: the same); a tracked crowd of 12
    # at 1280×720 +10-16 %, of 24 +18-28 % (2026-12-20).
    DEVICE_CHUNK, CPU_CHUNK = 16, 2

    def __init__(
        self,
        session: ort.InferenceSession,
        chunk: int = DEVICE_CHUNK,
        lane_session: ort.InferenceSession | None = None,
        lanes: int = 1,
    ) -> None:
        """chunk: crops per ONNX call at most (``DEVICE_CHUNK``, ``CPU_CHUNK``); the
        runtime's memory arena keeps the peak of the largest batch it ever ran, so an
        unbounded batch (8 frames of a crowd) would hold hundreds of MB for good.

        lanes, lane_session: a batch of two or more crops is cut into calls
        (``lane_jobs``) that ``lanes`` threads take in turn and run at the same time on
        ``lane_session`` (the same model with one intra-op thread per lane; ONNX Runtime
        runs one session from several threads). On a CPU this beats one call spread over
        the cores: BlazePose's small convolutions parallelise poorly inside a call (2 cores:
        2 crops 11 → 8 ms, 6 crops 29 → 25 ms). A single crop runs on ``session``."""
        if chunk < 1:
            raise ValueError(f"chunk: expected ≥ 1, got {chunk}")
        if lanes < 1 or (lanes > 1 and lane_session is None):
            raise ValueError(f"lanes: expected 1, or ≥ 2 with a lane_session; got {lanes}")
        self.chunk = chunk
        for s in (session, lane_session):
            if s is None:
                continue
            inputs = s.get_inputs()
            outputs = {o.name for o in s.get_outputs()}
            missing = {self.LD_3D, self.POSE_FLAG, self.WORLD_3D} - outputs
            if len(inputs) != 1 or missing:
                raise ValueError(
                    f"session: expected 1 input and outputs {self.LD_3D}, {self.POSE_FLAG}, "
                    f"{self.WORLD_3D}; got inputs {[i.name for i in inputs]}, outputs {outputs}"
                )
        self.session = session
        self.input_name = session.get_inputs()[0].name
        self.lane_session = lane_session
        self.lanes = lanes
        self._pool = ThreadPoolExecutor(lanes, "landmarks") if lanes > 1 else None
        self._local = threading.local()  # each calling thread's crop buffers

    def release_memory(self) -> None:
        """Hand the runtime's unused memory back (``accel.shrink_arena``), every session, and
        the threads' crop buffers (each thread makes new ones at its next call)."""
        crop = {self.input_name: np.zeros((1, CROP_SIZE, CROP_SIZE, 3), np.float32)}
        for s in (self.session, self.lane_session):
            if s is not None:
                shrink_arena(s, crop)
        self._local = threading.local()

    def run(self, crops: np.ndarray, affines: np.ndarray, shared: bool = False) -> LandmarkBatch:
        """crops (P, 256, 256, 3) float32 RGB in [0, 1], affines (P, 2, 3) frame → crop.

        One ONNX call per ``chunk`` crops (none for P = 0); with lanes, each lane takes the
        next call when it is free (``lane_jobs``).
        shared: other work runs beside this call (the proposals): a single crop then runs on
        one lane, not spread over the cores (two threads gain it 8 % alone, and take a core
        from that work).
        """
        _check("crops", crops, (None, CROP_SIZE, CROP_SIZE, 3))
        _check("affines", affines, (crops.shape[0], 2, 3))
        return self._calls(affines, lambda job: crops[job], shared)

    def landmark(
        self, frames: Sequence[np.ndarray], rois: Sequence[Rois], shared: bool = False
    ) -> LandmarkBatch:
        """BlazePose on the regions rois[i] of frames[i] (H, W, 3) BGR uint8, every frame's
        in turn, as ``run`` on their crops (``crop_rois``). Each call cuts its own crops, on
        the lane that runs it, into that thread's buffers: the lanes crop at the same time,
        and no frame allocates crops (6 crops cut on the calling thread before the lanes
        started took 4-6 ms of a 640 × 480 frame's 38 on 2 cores, the lanes idle)."""
        if len(rois) != len(frames):
            raise ValueError(f"rois: expected {len(frames)} entries, got {len(rois)}")
        for f in frames:
            check_frame(f)
        owner = np.repeat(np.arange(len(frames)), [len(r) for r in rois])  # (P,) each's frame
        affines = np.concatenate([roi_affines(r) for r in rois]) if rois else np.zeros((0, 2, 3))

        def crops(job: slice) -> np.ndarray:
            rows = range(*job.indices(len(owner)))
            out, pixels = self._buffers(len(rows))
            return warp_crops([frames[owner[i]] for i in rows], affines[job], out, pixels)

        return self._calls(affines, crops, shared)

    def _buffers(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """This thread's crop buffers for n crops: float32 (n, 256, 256, 3) and its uint8
        scratch, grown when a call needs more."""
        have: tuple[np.ndarray, np.ndarray] | None = getattr(self._local, "buffers", None)
        if have is None or len(have[0]) < n:
            shape = (n, CROP_SIZE, CROP_SIZE, 3)
            have = self._local.buffers = (np.empty(shape, np.float32), np.empty(shape, np.uint8))
        return have[0][:n], have[1][:n]

    def _calls(
        self, affines: np.ndarray, crops: Callable[[slice], np.ndarray], shared: bool
    ) -> LandmarkBatch:
        """The P = len(affines) crops' landmarks, ``crops(job)`` giving the crops of a call
        (on the thread that runs it)."""
        p = affines.shape[0]
        names = [self.LD_3D, self.POSE_FLAG, self.WORLD_3D]

        def call(session: ort.InferenceSession, job: slice) -> list[np.ndarray]:
            part = np.ascontiguousarray(crops(job), np.float32)
            return list(session.run(names, {self.input_name: part}))

        chunks = [slice(i, min(i + self.chunk, p)) for i in range(0, p, self.chunk)]
        if p == 1 and shared and self.lane_session is not None:
            outs = [call(self.lane_session, slice(0, 1))]
        elif self._pool is None or p <= 1:
            outs = [call(self.session, job) for job in chunks]
        else:
            lane = self.lane_session
            assert lane is not None
            jobs = lane_jobs(p, self.lanes, self.chunk)
            outs = list(self._pool.map(lambda job: call(lane, job), jobs))
        if not outs:
            outs = [[np.zeros((0, NUM_MODEL_LANDMARKS * 5)), np.zeros((0, 1)),
                     np.zeros((0, NUM_MODEL_LANDMARKS * 3))]]  # fmt: skip
        ld, flag, world = (np.concatenate([o[k] for o in outs]) for k in range(3))
        return decode_landmarks(ld, world, flag, affines)


def lane_jobs(p: int, lanes: int, chunk: int) -> list[slice]:
    """The calls a batch of p crops is cut into for lanes that each take the next call when
    free: ``chunk`` crops a call, largest first, and the last ``lanes`` crops one a call, so
    the lanes end together even when one of them was slowed (the proposals, Stage III and
    the crops share its core). 6 crops, 2 lanes, chunk 2: [2, 2, 1, 1]."""
    if p < 0 or lanes < 1 or chunk < 1:
        raise ValueError(f"lane_jobs: expected p ≥ 0, lanes ≥ 1, chunk ≥ 1; got {p, lanes, chunk}")
    bulk = max(p - lanes, 0)
    return [slice(s, min(s + chunk, bulk)) for s in range(0, bulk, chunk)] + [
        slice(i, i + 1) for i in range(bulk, p)
    ]


def _skeleton_map() -> np.ndarray:
    """(J, 33) linear map from BlazePose landmarks to the project skeleton (rows sum to 1)."""
    b = {n: i for i, n in enumerate(BLAZEPOSE_NAMES)}
    j = {n: i for i, n in enumerate(JOINT_NAMES)}
    w = np.zeros((NUM_JOINTS, NUM_LANDMARKS))

    def mix(joint: str, parts: dict[str, float]) -> None:
        for name, weight in parts.items():
            w[j[joint], b[name]] += weight

    hips = {"left_hip": 0.5, "right_hip": 0.5}
    shoulders = {"left_shoulder": 0.5, "right_shoulder": 0.5}
    # Spine and chest sit along pelvis → neck at the rest skeleton's fractions.
    rest = {n: REST_OFFSETS[j[n]] for n in ("spine", "chest", "neck")}
    torso = sum(abs(v[1]) for v in rest.values())
    f_spine = abs(rest["spine"][1]) / torso
    f_chest = (abs(rest["spine"][1]) + abs(rest["chest"][1])) / torso
    # Clavicle: the rest fraction of the neck → shoulder span.
    clav = abs(REST_OFFSETS[j["left_clavicle"]][0])
    f_clav = clav / (clav + abs(REST_OFFSETS[j["left_shoulder"]][0]))

    mix("pelvis", hips)
    mix("neck", shoulders)
    for joint, f in (("spine", f_spine), ("chest", f_chest)):
        mix(joint, {k: v * (1 - f) for k, v in hips.items()})
        mix(joint, {k: v * f for k, v in shoulders.items()})
    mix("head", {"left_ear": 0.5, "right_ear": 0.5})
    for side in ("left", "right"):
        mix(f"{side}_clavicle", {k: v * (1 - f_clav) for k, v in shoulders.items()})
        mix(f"{side}_clavicle", {f"{side}_shoulder": f_clav})
        mix(f"{side}_hand", {f"{side}_index": 0.5, f"{side}_pinky": 0.5})
        mix(f"{side}_toe", {f"{side}_foot_index": 1.0})
        for part in ("eye", "ear", "shoulder", "elbow", "wrist", "hip", "knee", "ankle"):
            mix(f"{side}_{part}", {f"{side}_{part}": 1.0})
    mix("nose", {"nose": 1.0})
    assert np.allclose(w.sum(axis=1), 1.0), "every skeleton joint must be mapped"
    return w


SKELETON_MAP: np.ndarray = _skeleton_map()  # (J, 33), constant


def landmarks_to_skeleton(batch: LandmarkBatch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """BlazePose landmarks → the project skeleton (``xnect.skeleton.JOINT_NAMES`` order).

    Returns joints_2d (P, J, 2) frame px, joints_3d (P, J, 3) metres relative to the pelvis
    (mid-hips) in camera axes, confidence (P, J) in [0, 1]: the landmark visibility (MediaPipe:
    "present in the image and not occluded"), averaged with the map's weights for derived
    joints.
    """
    w = SKELETON_MAP
    joints_2d = np.einsum("jk,pkc->pjc", w, batch.landmarks_2d)
    joints_3d = np.einsum("jk,pkc->pjc", w, batch.world)
    joints_3d = joints_3d - joints_3d[:, :1]
    confidence = np.einsum("jk,pk->pj", w, batch.visibility)
    return joints_2d, joints_3d, confidence
