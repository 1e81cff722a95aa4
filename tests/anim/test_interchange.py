"""glTF and USD out, opened in the real client: Blender (bpy 5.0, its own environment .venv-blender made
by scripts/setup.sh) imports what `perfcap body solve -o take.glb|.usda|...` writes and reads the joints
where the solve put them; the Khronos validator and pxr.UsdValidation check the files."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from perfcap.body.c3d import MarkerTake, read_markers, write_markers
from perfcap.cli.main import main
from perfcap.config import REPO_ROOT, shared_path

BLENDER_PY = REPO_ROOT / ".venv-blender" / "bin" / "python"
READ_SCENE = Path(__file__).parents[1] / "blender" / "read_scene.py"


def blender_read(path: Path, fps: float, frames: list[int]) -> dict:
    """What Blender reads from ``path`` (tests/blender/read_scene.py): rate, bones, heads at ``frames``."""
    assert BLENDER_PY.exists(), f"{BLENDER_PY} missing: run scripts/setup.sh (scripts/setup.d/blender.sh)"
    r = subprocess.run([str(BLENDER_PY), str(READ_SCENE), str(path), str(fps), *map(str, frames)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(next(line[4:] for line in r.stdout.splitlines() if line.startswith("JSON")))


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    """A real 120 Hz capture (CMU 85_02, 2 s) solved by the CLI to glTF, USD and BVH."""
    t = read_markers(shared_path("data", "mocap", "real", "85_02.c3d"))
    d = tmp_path_factory.mktemp("gltf")
    take = d / "take.npz"
    write_markers(take, MarkerTake(t.names, t.positions[:240], t.missing[:240], t.rate_hz))
    for suffix in ("glb", "gltf", "usda", "usdc", "fbx", "bvh"):
        assert main(["body", "solve", str(take), "-o", str(d / f"take.{suffix}"), "--fp32"]) == 0
    from perfcap.anim.bvh import read_bvh
    from perfcap.anim.skeleton import fk

    bvh = read_bvh(d / "take.bvh")  # the same solve's joints, through the format already trusted
    rot, pos = bvh.local_pose()
    return d, bvh, fk(rot, pos, bvh.skeleton.parents)[1]  # [F, J, 3] cm, Y up


@pytest.mark.parametrize("suffix", ["glb", "gltf", "usda", "usdc", "fbx"])
def test_blender_reads_the_solved_joints(solved, suffix):
    d, bvh, world = solved
    frames = [0, 117, len(world) - 1]
    got = blender_read(d / f"take.{suffix}", 120.0, frames)
    assert got["fps"] == 120.0
    assert got["action_range"] == [0.0, len(world) - 1.0]  # glTF time 0 / USD time code 0 is frame 0
    assert got["bones"] == list(bvh.skeleton.names)
    for f in frames:
        heads = np.array([got["heads"][str(f)][n] for n in bvh.skeleton.names])  # m, Blender Z up
        ours = world[f] * 0.01
        ours = np.stack([ours[:, 0], -ours[:, 2], ours[:, 1]], axis=-1)  # Y up -> Blender's Z up (both importers)
        assert np.abs(heads - ours).max() < 1e-3, f  # within 1 mm at every joint


def test_gltf_times_are_frames_over_the_rate(solved):
    import pygltflib

    d, _, world = solved
    g = pygltflib.GLTF2.load(str(d / "take.glb"))
    acc = g.accessors[g.animations[0].samplers[0].input]
    assert acc.count == len(world) and acc.min == [0.0] and acc.max[0] == pytest.approx((len(world) - 1) / 120.0)


def test_unknown_output_suffix_lists_the_writers(solved, capsys):
    d, _, _ = solved
    assert main(["body", "solve", str(d / "take.npz"), "-o", str(d / "take.fbx2")]) == 2
    err = capsys.readouterr().err
    assert ".glb" in err and ".bvh" in err and not (d / "take.fbx2").exists()


@pytest.mark.parametrize("suffix", ["glb", "gltf"])
def test_khronos_validator_finds_nothing(solved, suffix):
    d, _, _ = solved
    tool = REPO_ROOT / "tools" / "gltf"
    assert (tool / "node_modules" / "gltf-validator").exists(), "run scripts/setup.sh (scripts/setup.d/gltf.sh)"
    r = subprocess.run(["node", str(tool / "validate.mjs"), str(d / f"take.{suffix}")], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    issues = json.loads(r.stdout)["issues"]
    assert (issues["numErrors"], issues["numWarnings"]) == (0, 0), issues["messages"][:5]


@pytest.mark.parametrize("suffix", ["usda", "usdc"])
def test_usd_passes_the_validators_and_usdskel_poses_it(solved, suffix):
    from pxr import Usd, UsdSkel, UsdValidation

    d, bvh, world = solved
    stage = Usd.Stage.Open(str(d / f"take.{suffix}"))
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    assert len(validators) >= 20
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    assert [e.GetMessage() for e in errors] == []
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode(), stage.GetTimeCodesPerSecond()) == (0, len(world) - 1, 120)
    query = UsdSkel.Cache().GetSkelQuery(UsdSkel.Skeleton(stage.GetPrimAtPath("/take/skeleton")))
    for f in (0, 117, len(world) - 1):
        got = np.array([list(m.ExtractTranslation()) for m in query.ComputeJointSkelTransforms(f)])
        assert np.abs(got - world[f]).max() < 0.1  # cm: within 1 mm


def test_cli_and_library_know_the_same_writers():
    from perfcap.body.solve import OUTPUT_SUFFIXES
    from perfcap.cli.body import SOLVED_SUFFIXES

    assert set(SOLVED_SUFFIXES) == set(OUTPUT_SUFFIXES)
    from perfcap.cli.speech import FORMATS as CLI_FORMATS
    from perfcap.speech.export import FORMATS

    assert set(CLI_FORMATS) == set(FORMATS)


def test_fbx_without_blender_is_one_clear_error_before_solving(solved, capsys, monkeypatch):
    d, _, _ = solved
    monkeypatch.setenv("PERFCAP_BLENDER_PYTHON", str(d / "no-blender" / "python"))
    assert main(["body", "solve", str(d / "take.npz"), "-o", str(d / "nb.fbx")]) == 2
    err = capsys.readouterr().err
    assert "FBX is written by Blender" in err and "scripts/setup.sh" in err and "solve:" not in err
    assert not (d / "nb.fbx").exists()


@pytest.fixture(scope="module")
def animated_head(tmp_path_factory):
    """A real recorded line (english.wav) animated by the CLI to the ICT head as glTF, and to curves JSON."""
    d = tmp_path_factory.mktemp("head")
    wav = shared_path("data", "speech", "english.wav")
    for out in ("line.glb", "line.gltf", "line.usda", "line.usdc", "line.fbx"):
        assert main(["speech", "animate", str(wav), "-o", str(d / out)]) == 0
    assert main(["speech", "animate", str(wav), "-o", str(d / "line.json"), "--names", "ict"]) == 0
    return d, json.loads((d / "line.json").read_text())


@pytest.mark.parametrize("suffix", ["glb", "gltf", "usda", "usdc", "fbx"])
def test_blender_plays_the_speech_curves_on_the_head(animated_head, suffix):
    d, curves = animated_head
    n = curves["frames"]
    frames = [0, n // 2, n - 1]
    got = blender_read(d / f"line.{suffix}", curves["fps"], frames)
    assert len(got["shape_key_names"]) == 53  # every ICT-FaceKit expression, animated or not
    driven = [name for name in curves["names"] if max(curves["curves"][name]) > 0.05]
    assert "jawOpen" in driven
    for f in frames:
        for name in got["shape_key_names"]:
            want = curves["curves"][name][f] if name in curves["names"] else 0.0
            assert abs(got["shape_keys"][str(f)][name] - want) <= 1e-3, (f, name)


def test_khronos_validator_finds_nothing_in_the_head(animated_head):
    d, _ = animated_head
    r = subprocess.run(["node", str(REPO_ROOT / "tools" / "gltf" / "validate.mjs"), str(d / "line.glb")],
                       capture_output=True, text=True, timeout=120)
    issues = json.loads(r.stdout)["issues"]
    assert (issues["numErrors"], issues["numWarnings"]) == (0, 0), issues["messages"][:5]


def test_usd_head_passes_the_validators(animated_head):
    from pxr import Usd, UsdValidation

    d, curves = animated_head
    stage = Usd.Stage.Open(str(d / "line.usda"))
    errors = UsdValidation.ValidationContext(UsdValidation.ValidationRegistry().GetOrLoadAllValidators()).Validate(stage)
    assert [e.GetMessage() for e in errors] == []
    assert stage.GetEndTimeCode() == curves["frames"] - 1 and stage.GetTimeCodesPerSecond() == curves["fps"]


@pytest.fixture(scope="module")
def rigged_head(tmp_path_factory):
    """Real video (franck, 2 s) read by `perfcap face rig` to the ICT head as glTF and FBX, and to curves."""
    d = tmp_path_factory.mktemp("face_head")
    video = shared_path("data", "face", "franck.mp4")
    args = ["--start", "4320", "--max-frames", "48", "--quiet", "--threads", "1"]
    for out in ("face.glb", "face.fbx"):
        assert main(["face", "rig", str(video), "-o", str(d / out), *args]) == 0
    assert main(["face", "rig", str(video), "-o", str(d / "face.json"), "--names", "ict", *args]) == 0
    return d, json.loads((d / "face.json").read_text())


@pytest.mark.parametrize("suffix", ["glb", "fbx"])
def test_blender_plays_the_face_rig_on_the_head(rigged_head, suffix):
    d, curves = rigged_head
    frames = [0, 24, 47]
    got = blender_read(d / f"face.{suffix}", curves["fps"], frames)
    assert len(got["shape_key_names"]) == 53
    assert max(curves["curves"]["jawOpen"]) > 0.05 and max(curves["curves"]["mouthSmile_L"]) > 0.05
    for f in frames:
        for name in got["shape_key_names"]:
            assert abs(got["shape_keys"][str(f)][name] - curves["curves"][name][f]) <= 1e-3, (f, name)
    r = subprocess.run(["node", str(REPO_ROOT / "tools" / "gltf" / "validate.mjs"), str(d / "face.glb")],
                       capture_output=True, text=True, timeout=120)
    issues = json.loads(r.stdout)["issues"]
    assert (issues["numErrors"], issues["numWarnings"]) == (0, 0), issues["messages"][:5]
