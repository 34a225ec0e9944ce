"""Distillation: label the user's own videos/images with the default pipeline (the teacher),
train the native networks on those labels, export the ONNX model folder, score it against the
teacher on held-out frames.

``xnect train distill --videos DIR --out DIR``: OUT ends up a model folder for
``xnect process --models OUT`` / ``xnect serve --models OUT`` (stage1.onnx, stage2.onnx,
native.json), beside checkpoint.pt (resumable), labels/ (teacher labels and frames, reused on
resume) and report.json (loss summary and held-out figures).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from xnect.media import IMAGE_SUFFIXES, Frame
from xnect.pipeline.types import FramePoses, PoseEstimator
from xnect.skeleton import JOINT_NAMES, LIMB_INDEX
from xnect.training.data import Augment, Sample, teacher_to_sample
from xnect.training.joints import JointTree, skeleton_index

VIDEO_SUFFIXES = frozenset({".avi", ".mp4", ".mov", ".mkv", ".webm", ".m4v"})


def collect_frames(folder: Path, per_video: int = 60, max_side: int = 0) -> list[Frame]:
    """Frames from every video (``per_video`` evenly spaced frames) and image in ``folder``
    (sorted, not recursive; a single file works too), as ``xnect.media.Frame`` (source: the
    file name; index: the frame in it; timestamp_us: its time in the video, 0 for a photo).
    ``max_side`` > 0 downsizes larger frames."""
    folder = Path(folder)
    files = [folder] if folder.is_file() else sorted(p for p in folder.iterdir() if p.is_file())
    out: list[Frame] = []
    for path in files:
        suffix = path.suffix.lower()
        if suffix in IMAGE_SUFFIXES:
            img = cv2.imread(str(path))
            if img is not None:
                out.append(Frame(0, 0, _shrink(img, max_side), path.name))
        elif suffix in VIDEO_SUFFIXES:
            cap = cv2.VideoCapture(str(path))
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
            want = set(np.linspace(0, max(n - 1, 0), min(per_video, n)).round().astype(int))
            i = 0
            while want:
                ok, img = cap.read()
                if not ok:
                    break
                if i in want:
                    t_us = round(i * 1e6 / fps)
                    out.append(Frame(i, t_us, _shrink(img, max_side), path.name))
                    want.discard(i)
                i += 1
            cap.release()
    if not out:
        raise FileNotFoundError(f"collect_frames: no readable video or image in {folder}")
    return out


def _shrink(img: np.ndarray, max_side: int) -> np.ndarray:
    h, w = img.shape[:2]
    if max_side <= 0 or max(h, w) <= max_side:
        return img
    s = max_side / max(h, w)
    return cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)


def split_holdout(frames: Sequence[Frame], fraction: float) -> tuple[list[int], list[int]]:
    """Indices (train, held out): the last ``fraction`` of each source's frames is held out
    (a contiguous block in time, so held-out frames are not neighbours of training frames)."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"holdout: expected a fraction in [0, 1), got {fraction}")
    train, held = [], []
    by_source: dict[str, list[int]] = {}
    for i, f in enumerate(frames):
        by_source.setdefault(f.source, []).append(i)
    for idx in by_source.values():
        idx = sorted(idx, key=lambda i: frames[i].index)
        k = round(len(idx) * (1.0 - fraction))
        if fraction > 0 and len(idx) > 1:
            k = min(k, len(idx) - 1)
        train += idx[:k]
        held += idx[k:]
    return train, held


def label_frames(teacher: PoseEstimator, frames: Sequence[Frame], cache: Path,
                 progress: bool = True) -> list[FramePoses]:  # fmt: skip
    """Teacher output per frame, cached in ``cache/labels.npz`` (reused when the frame list is
    the same)."""
    from tqdm import tqdm

    cache.mkdir(parents=True, exist_ok=True)
    path = cache / "labels.npz"
    key = json.dumps([[f.source, f.index, list(f.image.shape)] for f in frames])
    if path.is_file():
        z = np.load(path, allow_pickle=False)
        if str(z["key"]) == key:
            return _unpack(z)
    out = []
    for f in tqdm(frames, desc="label", unit="frame", disable=not progress):
        (poses,) = teacher.estimate([f.image])
        out.append(poses)
    counts = np.asarray([len(p) for p in out])
    np.savez_compressed(
        path,
        key=np.asarray(key),
        counts=counts,
        joints_2d=np.concatenate([p.joints_2d for p in out]),
        confidence=np.concatenate([p.confidence for p in out]),
        joints_3d=np.concatenate([p.joints_3d for p in out]),
        boxes=np.concatenate([p.boxes for p in out]),
        scores=np.concatenate([p.scores for p in out]),
        sizes=np.asarray([[p.width, p.height] for p in out]),
    )
    return out


def _unpack(z: Any) -> list[FramePoses]:
    out, start = [], 0
    for n, (w, h) in zip(z["counts"], z["sizes"], strict=True):
        sl = slice(start, start + int(n))
        start += int(n)
        out.append(FramePoses(joints_2d=z["joints_2d"][sl], confidence=z["confidence"][sl],
                              joints_3d=z["joints_3d"][sl], boxes=z["boxes"][sl],
                              scores=z["scores"][sl], width=int(w), height=int(h)))  # fmt: skip
    return out


# ---- held-out accuracy against the teacher -----------------------------------------------------


def match_to_teacher(
    student: FramePoses, teacher: FramePoses, tree: JointTree, min_conf: float = 0.5
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hungarian matching of student people to the teacher's people with a visible neck, on the
    mean 2D distance over joints both see, relative to the teacher person's size; pairs beyond
    0.5 of the size are not matched. Returns (student index, teacher index, teacher_keep (Pt,))."""
    from scipy.optimize import linear_sum_assignment

    idx = skeleton_index(tree.names)
    t_vis = teacher.confidence[:, idx] >= min_conf
    t_keep = t_vis[:, tree.neck]
    if not t_keep.any() or len(student) == 0:
        return np.zeros(0, int), np.zeros(0, int), t_keep
    t_xy = teacher.joints_2d[:, idx]
    s_xy = student.joints_2d[:, idx]
    s_vis = student.confidence[:, idx] > 0
    size = np.asarray([_extent(t_xy[k][t_vis[k]]) for k in range(len(teacher))])
    both = s_vis[:, None] & t_vis[None]
    d = np.linalg.norm(s_xy[:, None] - t_xy[None], axis=-1)
    cost = np.where(both, d, 0).sum(-1) / np.maximum(both.sum(-1), 1) / size[None]
    cost = np.where(both.any(-1), cost, 1e3)
    cost[:, ~t_keep] = 1e3
    rows, cols = linear_sum_assignment(cost)
    ok = cost[rows, cols] < 0.5
    return rows[ok], cols[ok], t_keep


def _extent(xy: np.ndarray) -> float:
    return float(max(np.ptp(xy, axis=0).max(), 1.0)) if len(xy) else 1.0


def accuracy_vs_teacher(
    student_out: Sequence[FramePoses],
    teacher_out: Sequence[FramePoses],
    tree: JointTree,
    mean_pose: np.ndarray | None = None,
) -> dict[str, Any]:
    """Held-out figures of the student against the teacher.

    recall / precision of people (teacher people with a visible neck); PCK@0.1 and @0.2 of the
    teacher person's 2D size over the teacher's visible Stage I joints of all teacher people
    (missed people and joints count as wrong); mean 2D error (px) over joints found on matched
    people; root-relative MPJPE (mm, no alignment) of matched people over all 28 joints and the
    12 limb joints, beside the error of always answering ``mean_pose`` (28, 3) (the training
    labels' mean) as a floor to beat."""
    idx = skeleton_index(tree.names)
    n_teacher = n_student = n_matched = 0
    pck = {0.1: [0, 0], 0.2: [0, 0]}
    err2d: list[float] = []
    mpjpe, mpjpe_limb, base, base_limb = [], [], [], []
    for s, t in zip(student_out, teacher_out, strict=True):
        rows, cols, keep = match_to_teacher(s, t, tree)
        n_teacher += int(keep.sum())
        n_student += len(s)
        n_matched += len(rows)
        t_vis = t.confidence[:, idx] >= 0.5
        paired = dict(zip(cols.tolist(), rows.tolist(), strict=True))
        for k in np.flatnonzero(keep):
            vis = t_vis[k]
            size = _extent(t.joints_2d[k, idx][vis])
            for thr in pck:
                pck[thr][1] += int(vis.sum())
            if k not in paired:
                continue
            r = paired[k]
            found = vis & (s.confidence[r, idx] > 0)
            d = np.linalg.norm(s.joints_2d[r, idx] - t.joints_2d[k, idx], axis=-1)
            err2d += d[found].tolist()
            for thr in pck:
                pck[thr][0] += int((found & (d < thr * size)).sum())
            e = np.linalg.norm(s.joints_3d[r] - t.joints_3d[k], axis=-1) * 1e3
            mpjpe.append(float(e.mean()))
            mpjpe_limb.append(float(e[LIMB_INDEX].mean()))
            if mean_pose is not None:
                b = np.linalg.norm(mean_pose - t.joints_3d[k], axis=-1) * 1e3
                base.append(float(b.mean()))
                base_limb.append(float(b[LIMB_INDEX].mean()))

    def mean(v: list[float]) -> float | None:
        return round(float(np.mean(v)), 1) if v else None

    return {
        "frames": len(teacher_out),
        "teacher_people": n_teacher,
        "student_people": n_student,
        "matched": n_matched,
        "recall": round(n_matched / n_teacher, 3) if n_teacher else None,
        "precision": round(n_matched / n_student, 3) if n_student else None,
        "pck2d@0.1": round(pck[0.1][0] / pck[0.1][1], 3) if pck[0.1][1] else None,
        "pck2d@0.2": round(pck[0.2][0] / pck[0.2][1], 3) if pck[0.2][1] else None,
        "error2d_px_matched": mean(err2d),
        "mpjpe_mm_matched": mean(mpjpe),
        "mpjpe_limbs_mm_matched": mean(mpjpe_limb),
        "mean_pose_mpjpe_mm": mean(base),
        "mean_pose_mpjpe_limbs_mm": mean(base_limb),
    }


def calibrate_peak_threshold(
    model_dir: Path,
    frames: Sequence[np.ndarray],
    labels: Sequence[FramePoses],
    tree: JointTree,
    thresholds: Sequence[float] = (0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7),
    threads: int = 1,
) -> tuple[float, list[dict[str, Any]]]:
    """The heatmap peak threshold with the best person F1 against the teacher on (training)
    frames, written into the model's manifest. Returns (threshold, the table tried)."""
    from dataclasses import asdict

    from xnect.pipeline.association import AssociationParams
    from xnect.pipeline.native import MANIFEST, NativeOptions, load_native_estimator

    table = []
    for thr in thresholds:
        params = AssociationParams(peak_threshold=thr)
        est = load_native_estimator(model_dir, NativeOptions(threads=threads, association=params))
        acc = accuracy_vs_teacher([est.estimate([f])[0] for f in frames], labels, tree)
        denom = acc["teacher_people"] + acc["student_people"]
        f1 = 2 * acc["matched"] / denom if denom else 0.0
        table.append({"peak_threshold": thr, "f1": round(f1, 3), "recall": acc["recall"],
                      "student_people": acc["student_people"]})  # fmt: skip
    best = max(table, key=lambda r: (r["f1"], -r["peak_threshold"]))
    thr = float(best["peak_threshold"])
    path = Path(model_dir) / MANIFEST
    manifest = json.loads(path.read_text())
    manifest["association"] = asdict(AssociationParams(peak_threshold=thr))
    path.write_text(json.dumps(manifest, indent=2))
    return thr, table


# ---- the whole run ----------------------------------------------------------------------------


@dataclass(frozen=True)
class DistillOptions:
    """per_video: frames taken from each video; holdout: share of each source held out;
    max_side: frames larger than this are downsized before labelling (0: keep);
    teacher_long_side: the teacher's MoveNet input long side (larger finds smaller people)."""

    per_video: int = 60
    holdout: float = 0.2
    max_side: int = 0
    teacher_long_side: int = 384
    threads: int = 1
    device: str = "cpu"
    progress: bool = True


def distill(
    videos: Path,
    out: Path,
    config: Any,
    options: DistillOptions = DistillOptions(),
    teacher_factory: Callable[[], PoseEstimator] | None = None,
) -> dict[str, Any]:
    """Label → train (resuming from OUT/checkpoint.pt) → export OUT as a model folder → score
    the exported model against the teacher on the held-out frames. ``config`` is a
    ``xnect.training.train.TrainConfig``. Returns the report (also in OUT/report.json)."""
    import torch

    from xnect.pipeline.native import NativeOptions, load_native_estimator
    from xnect.training.export import write_model_dir
    from xnect.training.train import Trainer, loss_summary

    torch.set_num_threads(max(1, options.threads))
    out = Path(out)
    tree = JointTree()
    t0 = time.perf_counter()
    frames = collect_frames(Path(videos), options.per_video, options.max_side)
    if teacher_factory is None:
        from xnect.pipeline.loading import load_default_estimator
        from xnect.pipeline.perframe import EstimatorOptions
        from xnect.pipeline.proposals import ProposalOptions

        def teacher_factory() -> PoseEstimator:
            proposals = ProposalOptions(whole_side=options.teacher_long_side)
            opts = EstimatorOptions(threads=options.threads, proposals=proposals)
            return load_default_estimator(None, opts)

    labels = label_frames(teacher_factory(), frames, out / "labels", options.progress)
    t_label = time.perf_counter() - t0
    train_idx, held_idx = split_holdout(frames, options.holdout)
    samples: list[Sample] = []
    for i in train_idx:
        p = labels[i]
        s = teacher_to_sample(frames[i].image, p.joints_2d, p.confidence, p.joints_3d, tree)
        if s.num_people:
            samples.append(s)
    if not samples:
        raise ValueError(f"distill: the teacher found no person with a visible neck in the "
                         f"{len(train_idx)} training frames from {videos}")  # fmt: skip
    trainer = Trainer(config, tree, out, options.device)
    resumed = trainer.load()
    t1 = time.perf_counter()
    history = trainer.fit(samples, progress=options.progress)
    t_train = time.perf_counter() - t1
    trainer.recalibrate_batchnorm(samples)
    mean_pose = np.concatenate([s.pose_3d for s in samples]).mean(axis=0)
    trainer.stage1.cpu()
    trainer.stage2.cpu()
    write_model_dir(out, trainer.stage1, trainer.stage2, tree, JOINT_NAMES,
                    config.long_side, extra={"trained_steps": trainer.step})  # fmt: skip
    calib = train_idx[:: max(1, len(train_idx) // 24)]
    threshold, table = calibrate_peak_threshold(
        out, [frames[i].image for i in calib], [labels[i] for i in calib], tree,
        threads=options.threads,
    )  # fmt: skip
    student = load_native_estimator(out, NativeOptions(threads=options.threads))
    held = [frames[i].image for i in held_idx]
    student_out = [student.estimate([f])[0] for f in held]
    report = {
        "frames": {
            "labelled": len(frames),
            "train": len(train_idx),
            "held_out": len(held_idx),
            "train_samples_with_people": len(samples),
        },
        "teacher_people_per_frame": round(float(np.mean([len(p) for p in labels])), 2),
        "resumed": resumed,
        "steps": trainer.step,
        "loss": loss_summary(history),
        "loss_curve": _curve(history),
        "peak_threshold": {"chosen": threshold, "on_train_frames": table},
        "held_out_vs_teacher": accuracy_vs_teacher(
            student_out, [labels[i] for i in held_idx], tree, mean_pose
        ),
        "seconds": {"label": round(t_label, 1), "train": round(t_train, 1)},
        "model_dir": str(out),
    }
    (out / "report.json").write_text(json.dumps(report, indent=2))
    return report


def _curve(history: Sequence[dict[str, float]], points: int = 10) -> list[dict[str, float]]:
    """The total loss averaged over ``points`` equal spans of the run."""
    if not history:
        return []
    spans = np.array_split(np.arange(len(history)), min(points, len(history)))
    return [
        {"step": int(history[int(s[-1])]["step"]),
         "total": round(float(np.mean([history[int(i)]["total"] for i in s])), 4),
         "stage2": round(float(np.mean([history[int(i)]["stage2"] for i in s])), 4)}
        for s in spans
    ]  # fmt: skip


def main(args: argparse.Namespace) -> int:
    """``xnect train distill`` handler."""
    from xnect.training.train import TrainConfig

    w, h = (int(v) for v in str(args.size).lower().split("x"))
    config = TrainConfig(
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        input_size=(w, h),
        long_side=args.long_side,
        sparse=not args.dense,
        augment=Augment(size=(w, h), long_side=args.long_side),
        checkpoint_every=args.checkpoint_every,
        fg_weight=args.fg_weight,
        norm=args.norm,
    )
    options = DistillOptions(per_video=args.per_video, holdout=args.holdout,
                             max_side=args.max_side, threads=args.threads,
                             teacher_long_side=args.teacher_long_side,
                             device=args.device, progress=not args.quiet)  # fmt: skip
    report = distill(Path(args.videos), Path(args.out), config, options)
    print(json.dumps(report, indent=2))
    return 0
