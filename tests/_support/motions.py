"""Real tracked motion for the exporters' tests: synthetic walkers (known θ, projected through
a camera, with noise) run through the real Stage III tracker on a known floor, then turned
into ``PersonMotion`` as every writer receives it."""

from __future__ import annotations

import numpy as np
from tracking._synth import frame_poses, observe, person_lengths, render, walking_theta
from xnect.export.motion import PersonMotion, people_motions
from xnect.skeleton import JOINT_NAMES
from xnect.tracking.camera import Camera, GroundPlane
from xnect.tracking.tracker import TrackedPerson, Tracker, TrackerOptions

W, H = 1280, 720
FPS = 30.0
TOES = [JOINT_NAMES.index("left_toe"), JOINT_NAMES.index("right_toe")]
CAMERA_HEIGHT = 1.2  # metres: the synthetic walkers' soles are about there


def tracked_walkers(frames: int = 45) -> list[list[TrackedPerson]]:
    """Two people walking for ``frames`` frames (30 fps) before a level camera whose floor is
    given (``CAMERA_HEIGHT`` below it: the synthetic roots are 0.3 m below the camera's centre,
    their soles about 0.9 m below that), person 2 unseen for frames 20–24. Returns the
    tracker's output."""
    plane = GroundPlane(camera_height=CAMERA_HEIGHT, pitch=0.0, roll=0.0)
    cam = Camera.from_fov(W, H, ground=plane)
    thetas = [
        walking_theta(frames, start=(-1.0, 0.3, 4.0), velocity=(0.3, 0, 0.1), yaw=0.4),
        walking_theta(frames, start=(1.0, 0.3, 5.0), velocity=(-0.2, 0, 0), phase=1.0),
    ]
    obs = observe(thetas, [person_lengths(1.0, 1), person_lengths(1.1, 2)], cam, seed=4)
    tracker = Tracker(cam, TrackerOptions(bone_frames=5))
    seq: list[list[TrackedPerson]] = []
    for t in range(frames):
        people = [0, 1] if not 20 <= t < 25 else [0]
        img = render(W, H, [obs.joints_2d[t, k] for k in people],
                     [(0, 0, 200), (200, 0, 0)][: len(people)], seed=t)  # fmt: skip
        seq.append(tracker.update(img, frame_poses(obs, t, people, W, H), 1 + t * 33_333))
    return seq


def walker_motions(frames: int = 45) -> list[PersonMotion]:
    """``tracked_walkers`` as PersonMotion (ids 1 and 2), contacts from the feet's height."""
    seq = tracked_walkers(frames)
    motions = people_motions(seq, FPS)
    out = []
    for m in motions:
        low = m.world_joints[:, TOES, 1]  # toes' height, metres
        contacts = np.clip(1.0 - low / 0.1, 0.0, 1.0)
        out.append(PersonMotion(**{**m.__dict__, "contacts": contacts}))
    return out
