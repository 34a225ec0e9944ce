"""Reading our GLB / VRMA files back without our writer: pygltflib for the document, numpy for
the accessors, forward kinematics from the nodes' own TRS — what a glTF reader computes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pygltflib as gl
from scipy.spatial.transform import Rotation

_DTYPE = {gl.FLOAT: np.float32, gl.UNSIGNED_BYTE: np.uint8, gl.UNSIGNED_SHORT: np.uint16,
          gl.UNSIGNED_INT: np.uint32}  # fmt: skip
_SIZE = {gl.SCALAR: 1, gl.VEC3: 3, gl.VEC4: 4, gl.MAT4: 16}


@dataclass
class Glb:
    """A parsed GLB: the document and its binary chunk."""

    gltf: gl.GLTF2
    blob: bytes

    @classmethod
    def parse(cls, data: bytes) -> Glb:
        gltf = gl.GLTF2.load_from_bytes(data)
        return cls(gltf, gltf.binary_blob())

    def accessor(self, index: int) -> np.ndarray:
        """(count,) or (count, k) values; MAT4 as (count, 4, 4) row-major."""
        acc = self.gltf.accessors[index]
        view = self.gltf.bufferViews[acc.bufferView]
        n = _SIZE[acc.type]
        dtype = np.dtype(_DTYPE[acc.componentType])
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        flat = np.frombuffer(self.blob, dtype, acc.count * n, start)
        if acc.type == gl.MAT4:
            return flat.reshape(acc.count, 4, 4).transpose(0, 2, 1)
        return flat.reshape(acc.count, n) if n > 1 else flat

    def parents(self) -> dict[int, int]:
        return {c: i for i, node in enumerate(self.gltf.nodes) for c in node.children or []}

    def animated_world_positions(self, nodes: list[int], time: float,
                                 animation: int = 0) -> np.ndarray:  # fmt: skip
        """World positions (len(nodes), 3) of ``nodes`` at ``time`` seconds of the animation
        (each channel's keys linearly interpolated, held before the first and after the last
        as glTF says; each node's rest TRS where it has no channel)."""
        trs = {}
        for i, node in enumerate(self.gltf.nodes):
            trs[i] = {"translation": np.array(node.translation or [0.0, 0.0, 0.0]),
                      "rotation": np.array(node.rotation or [0.0, 0.0, 0.0, 1.0]),
                      "scale": np.array(node.scale or [1.0, 1.0, 1.0])}  # fmt: skip
        anim = self.gltf.animations[animation]
        for ch in anim.channels:
            sampler = anim.samplers[ch.sampler]
            times = self.accessor(sampler.input).astype(np.float64)
            values = self.accessor(sampler.output).astype(np.float64)
            value = np.array([np.interp(time, times, v) for v in values.T])
            if ch.target.path == "rotation":
                value /= np.linalg.norm(value)
            trs[ch.target.node][ch.target.path] = value
        parents = self.parents()
        cache: dict[int, np.ndarray] = {}

        def world(i: int) -> np.ndarray:
            if i not in cache:
                m = np.eye(4)
                m[:3, :3] = Rotation.from_quat(trs[i]["rotation"]).as_matrix() * trs[i]["scale"]
                m[:3, 3] = trs[i]["translation"]
                cache[i] = world(parents[i]) @ m if i in parents else m
            return cache[i]

        return np.array([world(i)[:3, 3] for i in nodes])
