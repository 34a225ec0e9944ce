"""Training samples for the native networks: COCO-format 2D keypoints, MPI-INF-3DHP /
MuCo-3DHP-format 3D annotations, teacher labels; augmentation. Numpy + OpenCV (no torch).

A ``Sample`` holds one image with P people in the Stage I joint set (``JointTree``, J joints)
and, for Stage II, the root-relative 3D pose in the project skeleton (28 joints).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from xnect.skeleton import JOINT_NAMES, NUM_JOINTS
from xnect.training.joints import JointTree, skeleton_index

DEFAULT_TREE = JointTree()


@dataclass(frozen=True)
class Sample:
    """image (H, W, 3) uint8 BGR; joints_2d (P, J, 2) pixels; visible (P, J) bool;
    joints_3d (P, J, 3) metres, camera axes, any origin (used through bone vectors);
    has_3d (P,) bool; pose_3d (P, 28, 3) metres root-relative in the project skeleton;
    pose_valid (P, 28) bool, the joints of pose_3d that are labelled."""

    image: np.ndarray
    joints_2d: np.ndarray
    visible: np.ndarray
    joints_3d: np.ndarray
    has_3d: np.ndarray
    pose_3d: np.ndarray
    pose_valid: np.ndarray

    def __post_init__(self) -> None:
        p, j = self.visible.shape
        expected = {
            "joints_2d": (p, j, 2), "joints_3d": (p, j, 3), "has_3d": (p,),
            "pose_3d": (p, NUM_JOINTS, 3), "pose_valid": (p, NUM_JOINTS),
        }  # fmt: skip
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(
                    f"Sample.{name}: expected shape {shape}, got {getattr(self, name).shape}"
                )
        if self.image.ndim != 3 or self.image.shape[2] != 3 or self.image.dtype != np.uint8:
            raise ValueError(f"Sample.image: expected (H, W, 3) uint8, got "
                             f"{self.image.shape} {self.image.dtype}")  # fmt: skip

    @property
    def num_people(self) -> int:
        return int(self.visible.shape[0])


def _no_3d(p: int, j: int) -> dict[str, np.ndarray]:
    return {
        "joints_3d": np.zeros((p, j, 3), np.float32),
        "has_3d": np.zeros(p, bool),
        "pose_3d": np.zeros((p, NUM_JOINTS, 3), np.float32),
        "pose_valid": np.zeros((p, NUM_JOINTS), bool),
    }


# ---- COCO-format 2D keypoints ------------------------------------------------------------

COCO17 = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
)  # fmt: skip


def coco_to_native(kpts: np.ndarray, tree: JointTree) -> tuple[np.ndarray, np.ndarray]:
    """COCO keypoints (P, 17, 3) (x, y, v) → joints (P, J, 2) pixels and visible (P, J).

    neck = mid-shoulders, pelvis = mid-hips, head = mid-ears (each only when both are
    labelled); v > 0 counts as labelled (hidden but annotated joints are still supervised).
    """
    p = kpts.shape[0]
    xy = np.zeros((p, tree.num_joints, 2), np.float32)
    vis = np.zeros((p, tree.num_joints), bool)
    lab = kpts[..., 2] > 0
    mids = {"neck": ("left_shoulder", "right_shoulder"), "pelvis": ("left_hip", "right_hip"),
            "head": ("left_ear", "right_ear")}  # fmt: skip
    for j, name in enumerate(tree.names):
        if name in COCO17:
            c = COCO17.index(name)
            xy[:, j], vis[:, j] = kpts[:, c, :2], lab[:, c]
        elif name in mids:
            a, b = (COCO17.index(n) for n in mids[name])
            xy[:, j] = 0.5 * (kpts[:, a, :2] + kpts[:, b, :2])
            vis[:, j] = lab[:, a] & lab[:, b]
    return xy, vis


def load_coco(json_path: Path, image_dir: Path | None = None,
              tree: JointTree = DEFAULT_TREE) -> list[Sample]:  # fmt: skip
    """All images of a COCO keypoints json that have at least one person with a labelled neck.

    Images are looked up as ``image_dir / file_name`` (default: the json's folder, then any
    file of that name below it)."""
    data = json.loads(Path(json_path).read_text())
    root = Path(image_dir) if image_dir else Path(json_path).parent
    by_image: dict[int, list[dict[str, object]]] = {}
    for ann in data.get("annotations", []):
        if ann.get("iscrowd", 0):
            continue
        by_image.setdefault(int(ann["image_id"]), []).append(ann)
    samples = []
    for img in data.get("images", []):
        anns = by_image.get(int(img["id"]), [])
        if not anns:
            continue
        kp = np.asarray([a["keypoints"] for a in anns], np.float32).reshape(len(anns), 17, 3)
        xy, vis = coco_to_native(kp, tree)
        keep = vis[:, tree.neck]
        if not keep.any():
            continue
        path = root / str(img["file_name"])
        if not path.is_file():
            found = sorted(root.rglob(Path(str(img["file_name"])).name))
            if not found:
                raise FileNotFoundError(f"load_coco: image {img['file_name']} not under {root}")
            path = found[0]
        image = cv2.imread(str(path))
        if image is None:
            raise ValueError(f"load_coco: cannot decode {path}")
        p = int(keep.sum())
        samples.append(Sample(image=image, joints_2d=xy[keep], visible=vis[keep],
                              **_no_3d(p, tree.num_joints)))  # fmt: skip
    return samples


# ---- MPI-INF-3DHP / MuCo-3DHP 3D annotations --------------------------------------------

# The 28-joint order of MPI-INF-3DHP (and MuCo-3DHP) annotations, mapped to project names.
MPI_INF_28 = (
    "spine3", "spine4", "spine2", "spine", "pelvis", "neck", "head", "head_top",
    "left_clavicle", "left_shoulder", "left_elbow", "left_wrist", "left_hand",
    "right_clavicle", "right_shoulder", "right_elbow", "right_wrist", "right_hand",
    "left_hip", "left_knee", "left_ankle", "left_foot", "left_toe",
    "right_hip", "right_knee", "right_ankle", "right_foot", "right_toe",
)  # fmt: skip
# The 17-joint order of the MPI-INF-3DHP test set.
MPI_INF_17 = (
    "head_top", "neck", "right_shoulder", "right_elbow", "right_wrist", "left_shoulder",
    "left_elbow", "left_wrist", "right_hip", "right_knee", "right_ankle", "left_hip",
    "left_knee", "left_ankle", "pelvis", "spine", "head",
)  # fmt: skip
# project skeleton name → annotation name (where they differ in meaning, the closest one)
_MPI_TO_PROJECT = {
    "pelvis": "pelvis", "spine": "spine", "chest": "spine3", "neck": "neck", "head": "head",
    "left_clavicle": "left_clavicle", "left_shoulder": "left_shoulder",
    "left_elbow": "left_elbow", "left_wrist": "left_wrist", "left_hand": "left_hand",
    "right_clavicle": "right_clavicle", "right_shoulder": "right_shoulder",
    "right_elbow": "right_elbow", "right_wrist": "right_wrist", "right_hand": "right_hand",
    "left_hip": "left_hip", "left_knee": "left_knee", "left_ankle": "left_ankle",
    "left_toe": "left_toe", "right_hip": "right_hip", "right_knee": "right_knee",
    "right_ankle": "right_ankle", "right_toe": "right_toe",
}  # fmt: skip


def mpi_to_sample(
    image: np.ndarray,
    annot2: np.ndarray,
    annot3: np.ndarray,
    names: tuple[str, ...],
    tree: JointTree = DEFAULT_TREE,
) -> Sample:
    """One image with P people: annot2 (P, K, 2) pixels, annot3 (P, K, 3) millimetres in the
    camera frame, joints named by ``names`` (``MPI_INF_28`` or ``MPI_INF_17``). Joints outside
    the image are marked not visible; the nose (not annotated) is never visible."""
    p = annot2.shape[0]
    pos = {n: i for i, n in enumerate(names)}
    j = tree.num_joints
    xy = np.zeros((p, j, 2), np.float32)
    xyz = np.zeros((p, j, 3), np.float32)
    vis = np.zeros((p, j), bool)
    h, w = image.shape[:2]
    for k, name in enumerate(tree.names):
        src = _MPI_TO_PROJECT.get(name)
        if src in pos:
            i = pos[str(src)]
            xy[:, k], xyz[:, k] = annot2[:, i], annot3[:, i] / 1000.0
            vis[:, k] = ((annot2[:, i] >= 0) & (annot2[:, i] < [w, h])).all(axis=1)
    pose = np.zeros((p, NUM_JOINTS, 3), np.float32)
    valid = np.zeros((p, NUM_JOINTS), bool)
    for k, name in enumerate(JOINT_NAMES):
        src = _MPI_TO_PROJECT.get(name)
        if src in pos:
            pose[:, k] = annot3[:, pos[str(src)]] / 1000.0
            valid[:, k] = True
    root = JOINT_NAMES.index("pelvis")
    pose = pose - pose[:, root : root + 1]
    return Sample(image=image, joints_2d=xy, visible=vis, joints_3d=xyz,
                  has_3d=np.ones(p, bool), pose_3d=pose, pose_valid=valid)  # fmt: skip


def _people_first(a: np.ndarray, dims: int, joints: int) -> np.ndarray:
    """An annotation array holding P people of ``joints`` × ``dims`` values in any of the
    layouts the .mat files use ((dims, joints, P), (P, joints·dims), (1, joints·dims), ...)
    → (P, joints, dims)."""
    a = np.asarray(a, dtype=np.float64).squeeze()
    if a.ndim == 3 and a.shape[:2] == (dims, joints):
        return a.transpose(2, 1, 0)
    if a.ndim == 2 and a.shape == (dims, joints):
        return a.T[None]
    flat = a.reshape(-1, joints * dims)
    return flat.reshape(-1, joints, dims)


def load_muco(folder: Path, tree: JointTree = DEFAULT_TREE) -> list[Sample]:
    """MuCo-3DHP-style folder: ``*.jpg`` images each beside a ``.mat`` of the same stem with
    ``annot2`` (2 × 28 × P pixels) and ``annot3`` (3 × 28 × P millimetres, camera frame) in the
    MPI-INF-3DHP 28-joint order."""
    from scipy.io import loadmat

    samples = []
    for img_path in sorted(Path(folder).glob("*.jpg")):
        mat_path = img_path.with_suffix(".mat")
        if not mat_path.is_file():
            continue
        m = loadmat(str(mat_path))
        for key in ("annot2", "annot3"):
            if key not in m:
                raise KeyError(f"load_muco: {mat_path} has no {key!r} (keys {sorted(m)})")
        a2 = _people_first(m["annot2"], 2, 28)
        a3 = _people_first(m["annot3"], 3, 28)
        image = cv2.imread(str(img_path))
        if image is None:
            raise ValueError(f"load_muco: cannot decode {img_path}")
        samples.append(mpi_to_sample(image, a2, a3, MPI_INF_28, tree))
    return samples


def load_mpi_inf_3dhp_test(sequence: Path, every: int = 10,
                           tree: JointTree = DEFAULT_TREE) -> list[Sample]:  # fmt: skip
    """An MPI-INF-3DHP test sequence folder (``TS1`` ...): ``annot_data.mat`` with ``annot2``
    (2 × 1 × 17 × N), ``annot3`` (3 × 1 × 17 × N, mm), ``valid_frame`` (N,), images
    ``imageSequence/img_%06d.jpg``; every ``every``-th valid frame. Needs h5py for the
    v7.3 files the dataset ships."""
    path = Path(sequence) / "annot_data.mat"
    try:
        from scipy.io import loadmat

        m = loadmat(str(path))
        a2, a3, valid = m["annot2"], m["annot3"], m["valid_frame"].reshape(-1)
        a2 = np.moveaxis(a2.reshape(2, 17, -1), 2, 0)  # (N, 17, 2)
        a3 = np.moveaxis(a3.reshape(3, 17, -1), 2, 0)
    except NotImplementedError:  # MATLAB v7.3 (HDF5)
        import h5py

        with h5py.File(path, "r") as f:
            a2 = np.asarray(f["annot2"]).reshape(-1, 17, 2)
            a3 = np.asarray(f["annot3"]).reshape(-1, 17, 3)
            valid = np.asarray(f["valid_frame"]).reshape(-1)
    samples = []
    for i in np.flatnonzero(valid)[::every]:
        img = Path(sequence) / "imageSequence" / f"img_{i + 1:06d}.jpg"
        image = cv2.imread(str(img))
        if image is None:
            raise FileNotFoundError(f"load_mpi_inf_3dhp_test: cannot read {img}")
        samples.append(mpi_to_sample(image, a2[i : i + 1], a3[i : i + 1], MPI_INF_17, tree))
    return samples


# ---- teacher labels (distillation) ----------------------------------------------------------


def teacher_to_sample(
    image: np.ndarray,
    joints_2d: np.ndarray,
    confidence: np.ndarray,
    joints_3d: np.ndarray,
    tree: JointTree = DEFAULT_TREE,
    min_confidence: float = 0.5,
) -> Sample:
    """Default-pipeline output for one frame (skeleton order: joints_2d (P, 28, 2) px,
    confidence (P, 28), joints_3d (P, 28, 3) metres root-relative) → a training sample.
    Joints with confidence ≥ ``min_confidence`` are visible; people without a visible neck
    are dropped; all 28 3D joints supervise Stage II."""
    idx = skeleton_index(tree.names)
    vis = confidence[:, idx] >= min_confidence
    keep = vis[:, tree.neck]
    p = int(keep.sum())
    return Sample(
        image=image,
        joints_2d=joints_2d[keep][:, idx].astype(np.float32),
        visible=vis[keep],
        joints_3d=joints_3d[keep][:, idx].astype(np.float32),
        has_3d=np.ones(p, bool),
        pose_3d=joints_3d[keep].astype(np.float32),
        pose_valid=np.ones((p, NUM_JOINTS), bool),
    )


# ---- augmentation -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Augment:
    """Random crop of ``size`` (w, h) input pixels from the image rescaled so its long side is
    ``long_side`` × a random factor in ``scale``, a random in-plane rotation within
    ±``rotate_deg``, horizontal flip with probability ``flip``, brightness/contrast jitter."""

    size: tuple[int, int] = (256, 192)
    long_side: int = 512
    scale: tuple[float, float] = (0.75, 1.3)
    rotate_deg: float = 15.0
    flip: float = 0.5
    jitter: float = 0.25

    def __call__(self, s: Sample, rng: np.random.Generator, tree: JointTree) -> Sample:
        h, w = s.image.shape[:2]
        w_out, h_out = self.size
        f = self.long_side / max(h, w) * rng.uniform(*self.scale)
        ang = np.deg2rad(rng.uniform(-self.rotate_deg, self.rotate_deg))
        # centre on a random person (or the image), shifted a little
        if s.num_people and rng.random() < 0.8:
            k = int(rng.integers(s.num_people))
            v = s.visible[k]
            c = s.joints_2d[k][v].mean(axis=0) if v.any() else np.array([w / 2, h / 2])
        else:
            c = np.array([rng.uniform(0, w), rng.uniform(0, h)])
        c = c + rng.normal(0, 0.15, 2) * np.array([w_out, h_out]) / f
        ca, sa = np.cos(ang) * f, np.sin(ang) * f
        m = np.array([[ca, -sa, 0.0], [sa, ca, 0.0]])
        m[:, 2] = np.array([w_out / 2, h_out / 2]) - m[:, :2] @ c
        flip = rng.random() < self.flip
        if flip:
            m = np.array([[-1.0, 0.0, w_out - 1.0], [0.0, 1.0, 0.0]]) @ np.vstack([m, [0, 0, 1]])
        img = cv2.warpAffine(s.image, m, (w_out, h_out), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT)  # fmt: skip
        alpha = 1.0 + rng.uniform(-self.jitter, self.jitter)
        beta = 255 * rng.uniform(-self.jitter, self.jitter) * 0.5
        img = np.clip(img.astype(np.float32) * alpha + beta, 0, 255).astype(np.uint8)
        xy = s.joints_2d @ m[:, :2].T + m[:, 2]
        inside = (xy >= 0).all(-1) & (xy[..., 0] < w_out) & (xy[..., 1] < h_out)
        vis = s.visible & inside
        j3, pose, valid = s.joints_3d, s.pose_3d, s.pose_valid
        if flip:  # mirror: swap left/right joints, negate x in 3D
            xy, vis, j3 = xy[:, tree.flip], vis[:, tree.flip], j3[:, tree.flip] * [-1, 1, 1]
            sk = _skeleton_flip()
            pose, valid = pose[:, sk] * [-1, 1, 1], valid[:, sk]
        return Sample(image=img, joints_2d=xy.astype(np.float32), visible=vis,
                      joints_3d=j3.astype(np.float32), has_3d=s.has_3d,
                      pose_3d=pose.astype(np.float32), pose_valid=valid)  # fmt: skip


def _skeleton_flip() -> np.ndarray:
    def swap(n: str) -> str:
        return ("right_" + n[5:]) if n.startswith("left_") else (
            ("left_" + n[6:]) if n.startswith("right_") else n)  # fmt: skip

    return np.asarray([JOINT_NAMES.index(swap(n)) for n in JOINT_NAMES])


SampleSource = Callable[[np.random.Generator], Sample]
