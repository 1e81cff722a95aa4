"""USD out (``.usda`` text, ``.usdc`` crate, ``.usd`` either): an animated UsdSkel skeleton.

Layout of the stage (written with usd-core's ``pxr``):

* ``/take`` a ``SkelRoot`` (the default prim), holding ``/take/skeleton``, a ``Skeleton`` whose ``joints``
  are the skeleton's joint paths (``Hips``, ``Hips/Spine``, ...: the hierarchy is in the paths),
  ``restTransforms`` the bone offsets (local, identity rotation) and ``bindTransforms`` their world
  transforms; its ``skel:animationSource`` is
* ``/take/skeleton/take``, a ``SkelAnimation``: per joint and time code, ``translations`` (cm),
  ``rotations`` (unit quaternions) and ``scales`` (1).

Units and axes: centimetres (``metersPerUnit`` 0.01), **Y up** (``upAxis``), as perfcap is; nothing is
converted. Time: ``timeCodesPerSecond`` and ``framesPerSecond`` are the take's rate and **time code k is
frame k**, from ``startTimeCode`` 0 to ``endTimeCode`` F - 1.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np

from perfcap.anim import rotations as R
from perfcap.anim.io import atomic_path
from perfcap.anim.skeleton import Skeleton, fk
from perfcap.errors import PerfcapError

SUFFIXES = (".usd", ".usda", ".usdc")


def joint_paths(skeleton: Skeleton) -> list[str]:
    """UsdSkel joint paths: each joint's name after its ancestors', ``/``-separated, made valid identifiers."""
    names = [_identifier(n) for n in skeleton.names]
    paths: list[str] = []
    for j, p in enumerate(skeleton.parents):
        paths.append(names[j] if p < 0 else f"{paths[p]}/{names[j]}")
    return paths


def write_skeleton(path: str | os.PathLike, skeleton: Skeleton, local_rot: np.ndarray, local_pos: np.ndarray,
                   fps: float, inputs=()) -> Path:
    """Write an animated skeleton: ``local_rot [F, J, 3, 3]`` and ``local_pos [F, J, 3]`` cm at ``fps`` Hz,
    to ``.usd``/``.usda``/``.usdc`` by suffix."""
    from pxr import Gf, UsdSkel, Vt

    f, j = local_rot.shape[:2]
    parents = np.asarray(skeleton.parents)
    rest_world = fk(np.broadcast_to(np.eye(3), (1, j, 3, 3)), skeleton.offsets[None], parents)[1][0]

    def translations(t: np.ndarray) -> list:  # USD matrices are row-major with the translation in the last row
        return [Gf.Matrix4d(1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, *map(float, x), 1) for x in t]

    quat = R.quat_normalize(R.mat_to_quat(local_rot)).astype(np.float32)  # [F, J, 4] w x y z
    with _stage(path, fps, f, "/take", inputs) as stage:
        skel = UsdSkel.Skeleton.Define(stage, "/take/skeleton")
        paths = joint_paths(skeleton)
        skel.CreateJointsAttr(paths)
        skel.CreateJointNamesAttr(list(skeleton.names))
        skel.CreateRestTransformsAttr(Vt.Matrix4dArray(translations(skeleton.offsets)))
        skel.CreateBindTransformsAttr(Vt.Matrix4dArray(translations(rest_world)))
        anim = UsdSkel.Animation.Define(stage, "/take/skeleton/take")
        anim.CreateJointsAttr(paths)
        tr, rot, sc = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr(), anim.CreateScalesAttr()
        sc.Set(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)] * j))
        for k in range(f):
            tr.Set(Vt.Vec3fArray.FromNumpy(local_pos[k].astype(np.float32)), k)
            rot.Set(Vt.QuatfArray([Gf.Quatf(float(q[0]), float(q[1]), float(q[2]), float(q[3])) for q in quat[k]]), k)
        UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    return Path(path)


def write_blend_shapes(path: str | os.PathLike, vertices: np.ndarray, triangles: np.ndarray, names: list[str],
                       deltas: np.ndarray, weights: np.ndarray, fps: float, inputs=()) -> Path:
    """A mesh with blend shapes and their weights animated, as UsdSkel has them: ``/head`` a ``SkelRoot``
    holding the ``Mesh`` ``/head/mesh`` (``vertices [V, 3]`` cm, ``triangles [T, 3]``) with one ``BlendShape``
    child per name (``deltas [N, V, 3]`` cm as offsets), bound to ``/head/skeleton`` (no joints), whose
    ``SkelAnimation`` holds ``weights [F, N]`` per time code (time code k = frame k at ``fps``)."""
    from pxr import UsdGeom, UsdSkel, Vt

    f = len(weights)
    with _stage(path, fps, f, "/head", inputs) as stage:
        mesh = UsdGeom.Mesh.Define(stage, "/head/mesh")
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(vertices, np.float32)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(triangles)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(np.asarray(triangles, np.int32).reshape(-1).tolist()))
        tokens = [_identifier(n) for n in names]
        targets = []
        for n, d in zip(tokens, deltas):
            shape = UsdSkel.BlendShape.Define(stage, f"/head/mesh/{n}")
            shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(d, np.float32)))
            targets.append(shape.GetPath())
        skel = UsdSkel.Skeleton.Define(stage, "/head/skeleton")
        skel.CreateJointsAttr([])
        anim = UsdSkel.Animation.Define(stage, "/head/skeleton/take")
        anim.CreateBlendShapesAttr(tokens)
        w_attr = anim.CreateBlendShapeWeightsAttr()
        for k in range(f):
            w_attr.Set(Vt.FloatArray.FromNumpy(np.asarray(weights[k], np.float32)), k)
        UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
        binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
        binding.CreateBlendShapesAttr(tokens)
        binding.CreateBlendShapeTargetsRel().SetTargets(targets)
    return Path(path)


def _identifier(name: str) -> str:
    from pxr import Tf

    return Tf.MakeValidIdentifier(name)


@contextlib.contextmanager
def _stage(path: str | os.PathLike, fps: float, frames: int, root: str, inputs=()):
    """A new stage written atomically to ``path`` (``.usdc`` crate, ``.usda`` text, ``.usd`` crate):
    centimetres, Y up, the take's rate, time codes 0 .. frames - 1, a ``SkelRoot`` at ``root`` as its default
    prim. Saved when the block ends."""
    from pxr import Sdf, Usd, UsdGeom, UsdSkel

    p = Path(path)
    if p.suffix.lower() not in SUFFIXES:
        raise PerfcapError(f"{p}: unknown USD suffix (use {', '.join(SUFFIXES)})")
    with atomic_path(p, inputs) as tmp:
        fmt = {".usdc": "usdc", ".usda": "usda"}.get(p.suffix.lower())
        layer = Sdf.Layer.CreateNew(str(tmp), {"format": fmt} if fmt else {})
        stage = Usd.Stage.Open(layer)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, 0.01)
        stage.SetTimeCodesPerSecond(fps)
        stage.SetFramesPerSecond(fps)
        stage.SetStartTimeCode(0)
        stage.SetEndTimeCode(frames - 1)
        stage.SetDefaultPrim(UsdSkel.Root.Define(stage, root).GetPrim())
        yield stage
        layer.Save()
