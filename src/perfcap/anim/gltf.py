"""glTF 2.0 out (``.glb`` binary, ``.gltf`` with the buffer embedded): an animated skeleton with a
skinned bone mesh, so the take is visible in any glTF viewer, DCC or engine.

Units and axes: glTF is metres, Y up, right-handed, as perfcap is (in centimetres): positions are scaled
by 0.01, axes kept. Frame ``k`` of the take is at time ``k / fps`` s: **glTF time 0 is frame 0** (BVH
and the CSV/JSON curves count frames from 0 too; Blender's importer puts time 0 on its frame 0 when its
scene rate is the take's).

Layout of the file:

* one node per joint, named as the skeleton's joints, parented as they are; its rest translation is the
  bone offset, its rest rotation identity;
* one animation, ``take``: a rotation channel per joint (LINEAR, unit quaternions ``xyzw``) and a
  translation channel for every joint whose local position moves (the root);
* one mesh, ``bones``: an octahedron from each joint's parent to the joint (none to the root, whose
  position is animated), bound rigidly to the parent (weights 1), skinned by the skin ``skeleton`` over all joint nodes; the mesh node sits at the scene root
  (the validator warns of a skinned mesh under a transform).

Written with pygltflib, atomically.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from perfcap.anim import rotations as R
from perfcap.anim.io import atomic_path
from perfcap.anim.skeleton import Skeleton, fk
from perfcap.errors import PerfcapError

SUFFIXES = (".glb", ".gltf")
CM_TO_M = 0.01


def _bone_mesh(rest_pos: np.ndarray, parents: np.ndarray, free: set[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Octahedral bones in the rest pose: vertices ``[V, 3]`` m, triangles ``[T, 3]``, the joint each
    vertex is bound to ``[V]`` (the bone's parent). No bone ends at a ``free`` joint (one whose position
    moves, the root): it is a translation, not a limb, and a shape bound to its parent would not follow."""
    verts, tris, joint = [], [], []
    for j, p in enumerate(parents):
        if p < 0 or j in free:
            continue
        a, b = rest_pos[p], rest_pos[j]
        d = b - a
        length = float(np.linalg.norm(d))
        if length < 1e-6:
            continue
        u = d / length
        side = np.cross(u, [0.0, 0.0, 1.0] if abs(u[2]) < 0.9 else [1.0, 0.0, 0.0])
        side /= np.linalg.norm(side)
        up = np.cross(u, side)
        w = 0.12 * length
        mid = a + 0.2 * d
        ring = [mid + w * side, mid + w * up, mid - w * side, mid - w * up]
        base = len(verts)
        verts += [a, *ring, b]
        joint += [p] * 6
        for k in range(4):
            r0, r1 = base + 1 + k, base + 1 + (k + 1) % 4
            tris += [(base, r1, r0), (base + 5, r0, r1)]
    if not verts:
        raise PerfcapError("the skeleton has no bone of non-zero length to draw")
    return np.array(verts, np.float32), np.array(tris, np.uint32), np.array(joint, np.uint16)


def write_skeleton(path: str | os.PathLike, skeleton: Skeleton, local_rot: np.ndarray, local_pos: np.ndarray,
                   fps: float, inputs=(), used: tuple[list[str], np.ndarray] | None = None) -> Path:
    """Write an animated skeleton: ``local_rot [F, J, 3, 3]`` and ``local_pos [F, J, 3]`` cm (each joint's
    rotation and position in its parent's frame) at ``fps`` Hz, to ``.glb`` or ``.gltf`` by suffix.

    ``used``: the markers the solve used, ``(names, [F, M] bool)``, kept in the scene's extras as
    ``perfcap_markers``: ``{"names": [...], "used": base64 of numpy.packbits of the [F, M] array}`` (the
    viewer shows used and dropped markers from it)."""
    import pygltflib as G

    p = Path(path)
    if p.suffix.lower() not in SUFFIXES:
        raise PerfcapError(f"{p}: unknown glTF suffix (use {', '.join(SUFFIXES)})")
    f, j = local_rot.shape[:2]
    parents = np.asarray(skeleton.parents)
    rest_rot = np.broadcast_to(np.eye(3), (1, j, 3, 3))
    rest_pos = fk(rest_rot, skeleton.offsets[None] * CM_TO_M, parents)[1][0]  # [J, 3] m
    quat = R.quat_normalize(R.mat_to_quat(local_rot))  # [F, J, 4] w x y z
    quat = np.where(quat[..., :1] < 0, -quat, quat)  # one hemisphere per key; then no flips between keys
    for k in range(1, f):  # the shorter way round from each key to the next (LINEAR interpolates componentwise)
        flip = (quat[k] * quat[k - 1]).sum(-1) < 0
        quat[k, flip] *= -1
    xyzw = np.concatenate([quat[..., 1:], quat[..., :1]], axis=-1).astype(np.float32)
    pos_m = (local_pos * CM_TO_M).astype(np.float32)
    moving = [i for i in range(j) if np.ptp(pos_m[:, i], axis=0).max() > 1e-7]
    times = (np.arange(f) / fps).astype(np.float32)
    verts, tris, vjoint = _bone_mesh(rest_pos, parents, set(moving))

    buf = _Buffers()
    add = buf.add

    FLOAT, USHORT, UINT = G.FLOAT, G.UNSIGNED_SHORT, G.UNSIGNED_INT
    a_pos = add(verts, G.VEC3, FLOAT, G.ARRAY_BUFFER, minmax=True)
    a_joints = add(np.stack([vjoint, 0 * vjoint, 0 * vjoint, 0 * vjoint], 1).astype(np.uint16), G.VEC4, USHORT,
                   G.ARRAY_BUFFER)
    a_weights = add(np.tile(np.array([1, 0, 0, 0], np.float32), (len(verts), 1)), G.VEC4, FLOAT, G.ARRAY_BUFFER)
    a_idx = add(tris.reshape(-1), G.SCALAR, UINT, G.ELEMENT_ARRAY_BUFFER, minmax=True)
    inv_bind = np.tile(np.eye(4, dtype=np.float32), (j, 1, 1))
    inv_bind[:, 3, :3] = -rest_pos  # column-major: the translation is the last column of the matrix
    a_ibm = add(inv_bind.reshape(j, 16), G.MAT4, FLOAT)
    a_time = add(times, G.SCALAR, FLOAT, minmax=True)

    nodes = []
    for i, name in enumerate(skeleton.names):
        nodes.append(G.Node(name=name, translation=pos_m[0, i].tolist(), rotation=xyzw[0, i].tolist(),
                            children=[c for c in range(j) if parents[c] == i]))
    roots = [i for i in range(j) if parents[i] < 0]
    mesh_node = len(nodes)
    nodes.append(G.Node(name="bones", mesh=0, skin=0))

    samplers, channels = [], []
    for i in range(j):
        samplers.append(G.AnimationSampler(input=a_time, output=add(xyzw[:, i], G.VEC4, FLOAT), interpolation="LINEAR"))
        channels.append(G.AnimationChannel(sampler=len(samplers) - 1, target=G.AnimationChannelTarget(node=i, path="rotation")))
    for i in moving:
        samplers.append(G.AnimationSampler(input=a_time, output=add(pos_m[:, i], G.VEC3, FLOAT), interpolation="LINEAR"))
        channels.append(G.AnimationChannel(sampler=len(samplers) - 1, target=G.AnimationChannelTarget(node=i, path="translation")))

    prim = G.Primitive(attributes=G.Attributes(POSITION=a_pos, JOINTS_0=a_joints, WEIGHTS_0=a_weights), indices=a_idx)
    doc = G.GLTF2(
        asset=G.Asset(version="2.0", generator="perfcap"),
        scene=0, scenes=[G.Scene(name="take", nodes=roots + [mesh_node], extras=_used_extras(used))],
        nodes=nodes, meshes=[G.Mesh(name="bones", primitives=[prim])],
        skins=[G.Skin(name="skeleton", joints=list(range(j)), skeleton=roots[0], inverseBindMatrices=a_ibm)],
        animations=[G.Animation(name="take", samplers=samplers, channels=channels)],
    )
    return buf.save(doc, p, inputs)


def _used_extras(used: tuple[list[str], np.ndarray] | None) -> dict:
    import base64

    if used is None:
        return {}
    names, mask = used
    bits = np.packbits(np.asarray(mask, bool).reshape(-1))
    return {"perfcap_markers": {"names": list(names), "frames": int(mask.shape[0]),
                                "used": base64.b64encode(bits.tobytes()).decode("ascii")}}


class _Buffers:
    """The one binary buffer of a glTF document, filled accessor by accessor (4-byte aligned)."""

    def __init__(self) -> None:
        self.blobs: list[bytes] = []
        self.views: list = []
        self.accessors: list = []

    def add(self, data: np.ndarray, kind: str, comp: int, target: int | None = None, minmax: bool = False) -> int:
        import pygltflib as G

        raw = np.ascontiguousarray(data).tobytes()
        offset = sum(len(b) for b in self.blobs)
        self.blobs.append(raw + b"\0" * (-len(raw) % 4))
        self.views.append(G.BufferView(buffer=0, byteOffset=offset, byteLength=len(raw), target=target))
        acc = G.Accessor(bufferView=len(self.views) - 1, componentType=comp, count=len(data), type=kind)
        if minmax:
            flat = data.reshape(len(data), -1)
            acc.min, acc.max = flat.min(0).tolist(), flat.max(0).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def save(self, doc, p: Path, inputs=()) -> Path:
        """Attach the buffer to ``doc`` and write it to ``p`` atomically: ``.glb`` binary, ``.gltf`` with the
        buffer as a data URI."""
        import pygltflib as G

        doc.accessors, doc.bufferViews = self.accessors, self.views
        doc.buffers = [G.Buffer(byteLength=sum(len(b) for b in self.blobs))]
        doc.set_binary_blob(b"".join(self.blobs))
        with atomic_path(p, inputs) as tmp:
            if p.suffix.lower() == ".glb":
                doc.save_binary(str(tmp))
            else:
                doc.convert_buffers(G.BufferFormat.DATAURI)
                doc.save_json(str(tmp))
        return p


def write_morph_animation(path: str | os.PathLike, vertices: np.ndarray, triangles: np.ndarray, names: list[str],
                          deltas: np.ndarray, weights: np.ndarray, fps: float, inputs=()) -> Path:
    """A mesh with morph targets and their weights animated: ``vertices [V, 3]`` cm, ``triangles [T, 3]``,
    one target per name with ``deltas [N, V, 3]`` cm, ``weights [F, N]`` at ``fps`` Hz (frame k at k / fps s).
    The target names are the mesh's ``extras.targetNames`` (Blender names its shape keys so)."""
    import pygltflib as G

    p = Path(path)
    if p.suffix.lower() not in SUFFIXES:
        raise PerfcapError(f"{p}: unknown glTF suffix (use {', '.join(SUFFIXES)})")
    buf = _Buffers()
    FLOAT = G.FLOAT
    a_pos = buf.add((vertices * CM_TO_M).astype(np.float32), G.VEC3, FLOAT, G.ARRAY_BUFFER, minmax=True)
    a_idx = buf.add(np.asarray(triangles, np.uint32).reshape(-1), G.SCALAR, G.UNSIGNED_INT, G.ELEMENT_ARRAY_BUFFER,
                    minmax=True)
    targets = [{"POSITION": buf.add((d * CM_TO_M).astype(np.float32), G.VEC3, FLOAT, G.ARRAY_BUFFER, minmax=True)}
               for d in deltas]
    f = len(weights)
    a_time = buf.add((np.arange(f) / fps).astype(np.float32), G.SCALAR, FLOAT, minmax=True)
    a_w = buf.add(np.asarray(weights, np.float32).reshape(-1), G.SCALAR, FLOAT)  # F keys x N weights, key-major
    prim = G.Primitive(attributes=G.Attributes(POSITION=a_pos), indices=a_idx, targets=targets)
    mesh = G.Mesh(name="head", primitives=[prim], weights=[0.0] * len(names), extras={"targetNames": list(names)})
    doc = G.GLTF2(
        asset=G.Asset(version="2.0", generator="perfcap"), scene=0, scenes=[G.Scene(name="take", nodes=[0])],
        nodes=[G.Node(name="head", mesh=0)], meshes=[mesh],
        animations=[G.Animation(name="take", samplers=[G.AnimationSampler(input=a_time, output=a_w, interpolation="LINEAR")],
                                channels=[G.AnimationChannel(sampler=0, target=G.AnimationChannelTarget(node=0, path="weights"))])],
    )
    return buf.save(doc, p, inputs)
