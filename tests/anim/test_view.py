"""`perfcap view`: the page opens in headless Chromium (Debian's, driven by Playwright) with no console
error, draws something, and shows the joints and the face where perfcap put them at a given frame."""

from __future__ import annotations

import json

import numpy as np
import pytest

from perfcap.anim.bvh import read_bvh
from perfcap.anim.skeleton import fk
from perfcap.cli.main import main
from perfcap.config import REPO_ROOT, shared_path

DEMO_BVH = REPO_ROOT / "src" / "perfcap" / "data" / "demo" / "demo_take.bvh"


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:  # its own browser download needs the network: Debian's chromium instead
        b = pw.chromium.launch(executable_path="/usr/bin/chromium",
                               args=["--use-gl=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"])
        yield b
        b.close()


def open_page(browser, path):
    page = browser.new_page(viewport={"width": 640, "height": 480})
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(path.as_uri())
    try:
        page.wait_for_function("window.perfcap && window.perfcap.ready", timeout=60000)
    except Exception:  # noqa: BLE001 - say what the page said
        pytest.fail(f"the page never became ready; its errors: {errors}")
    return page, errors


def test_a_solved_take_plays_where_the_bvh_puts_it(browser, tmp_path):
    assert main(["view", str(DEMO_BVH), "-o", str(tmp_path / "take.html")]) == 0
    bvh = read_bvh(DEMO_BVH)
    world = fk(*bvh.local_pose(), bvh.skeleton.parents)[1] * 0.01  # m, Y up: the page's (glTF's) frame
    page, errors = open_page(browser, tmp_path / "take.html")
    assert page.evaluate("[perfcap.frames, Math.round(perfcap.fps)]") == [len(world), round(bvh.fps)]
    for k in (0, len(world) // 2, len(world) - 1):
        page.evaluate(f"perfcap.setFrame({k})")
        for j in (0, 5, len(bvh.skeleton.names) - 1):
            got = page.evaluate(f"perfcap.jointPosition({json.dumps(bvh.skeleton.names[j])})")
            assert np.abs(np.array(got) - world[k, j]).max() < 1e-3, (k, bvh.skeleton.names[j])  # 1 mm
    page.evaluate("perfcap.setFrame(0)")
    page.click("#play")  # plays: the frame moves on in time
    page.wait_for_timeout(700)
    page.click("#play")
    assert 0 < page.evaluate("perfcap.frame()") < len(world)
    shot = np.frombuffer(page.screenshot(type="png"), np.uint8)
    import cv2

    img = cv2.imdecode(shot, cv2.IMREAD_COLOR)[:-44]  # the 3D view, not the control bar
    background = np.array([0x28, 0x24, 0x20])  # BGR of the page's background
    assert (np.abs(img.astype(int) - background).sum(-1) > 60).mean() > 0.01  # the figure covers > 1 %
    assert errors == []


def test_the_talking_head_plays_the_curves(browser, tmp_path):
    wav = shared_path("data", "speech", "english.wav")
    assert main(["speech", "animate", str(wav), "-o", str(tmp_path / "line.glb")]) == 0
    assert main(["speech", "animate", str(wav), "-o", str(tmp_path / "line.json"), "--names", "ict"]) == 0
    assert main(["view", str(tmp_path / "line.glb"), "-o", str(tmp_path / "line.html"), "--audio", str(wav)]) == 0
    curves = json.loads((tmp_path / "line.json").read_text())
    page, errors = open_page(browser, tmp_path / "line.html")
    k = int(np.argmax(curves["curves"]["jawOpen"]))
    page.evaluate(f"perfcap.setFrame({k})")
    for name in ("jawOpen", "mouthPucker", "mouthClose"):
        assert abs(page.evaluate(f"perfcap.morphWeight('{name}')") - curves["curves"][name][k]) < 1e-3
    page.wait_for_function("isFinite(perfcap.audioSeconds())", timeout=30000)  # the line's sound is in the page
    assert abs(page.evaluate("perfcap.audioSeconds()") - curves["frames"] / curves["fps"]) < 0.1
    assert errors == []


def test_bad_inputs_are_one_clear_error(tmp_path, capsys):
    (tmp_path / "x.txt").write_text("not a result")
    assert main(["view", str(tmp_path / "x.txt"), "-o", str(tmp_path / "v.html")]) == 2
    assert main(["view", str(DEMO_BVH), "-o", str(tmp_path / "v.htm")]) == 2
    assert main(["view", str(tmp_path / "none.glb"), "-o", str(tmp_path / "v.html")]) == 2
    err = capsys.readouterr().err
    assert "plays .glb" in err and "unknown output suffix" in err and "no such file" in err
    assert not (tmp_path / "v.html").exists()


def test_a_solve_is_shown_over_its_observed_markers(browser, tmp_path):
    from perfcap.body.c3d import MarkerTake, read_markers, write_markers

    t = read_markers(shared_path("data", "mocap", "real", "85_02.c3d"))
    take = MarkerTake(t.names, t.positions[:120], t.missing[:120], t.rate_hz)
    write_markers(tmp_path / "take.npz", take)
    assert main(["body", "solve", str(tmp_path / "take.npz"), "-o", str(tmp_path / "take.glb")]) == 0
    assert main(["view", str(tmp_path / "take.glb"), "--markers", str(tmp_path / "take.npz"),
                 "-o", str(tmp_path / "take.html")]) == 0
    page, errors = open_page(browser, tmp_path / "take.html")
    k = 60
    page.evaluate(f"perfcap.setFrame({k})")
    drawn = page.evaluate(f"[...Array({len(take.names)}).keys()].map((i) => perfcap.markerPosition(i))")
    for i, got in enumerate(drawn):
        if take.missing[k, i]:
            assert got is None
        else:
            assert np.abs(np.array(got) - take.positions[k, i] * 0.01).max() < 1e-5  # m, as the skeleton's
    assert errors == []
    short = MarkerTake(t.names, t.positions[:50], t.missing[:50], t.rate_hz)
    write_markers(tmp_path / "short.npz", short)
    assert main(["view", str(tmp_path / "take.glb"), "--markers", str(tmp_path / "short.npz"),
                 "-o", str(tmp_path / "bad.html")]) == 2  # another take's markers: refused


def test_a_second_solve_is_drawn_beside_on_the_same_clock(browser, tmp_path):
    from perfcap.body.c3d import MarkerTake, read_markers, write_markers

    t = read_markers(shared_path("data", "mocap", "real", "85_02.c3d"))
    write_markers(tmp_path / "take.npz", MarkerTake(t.names, t.positions[:120], t.missing[:120], t.rate_hz))
    assert main(["body", "solve", str(tmp_path / "take.npz"), "-o", str(tmp_path / "take.glb")]) == 0
    assert main(["body", "solve", str(tmp_path / "take.npz"), "-o", str(tmp_path / "raw.bvh"), "--no-refine"]) == 0
    assert main(["view", str(tmp_path / "take.glb"), "--beside", str(tmp_path / "raw.bvh"),
                 "-o", str(tmp_path / "two.html")]) == 0
    raw = read_bvh(tmp_path / "raw.bvh")
    world = fk(*raw.local_pose(), raw.skeleton.parents)[1] * 0.01
    page, errors = open_page(browser, tmp_path / "two.html")
    page.wait_for_function("window.perfcap.besideReady === true", timeout=30000)
    for k in (0, 90):
        page.evaluate(f"perfcap.setFrame({k})")
        got = page.evaluate("perfcap.besideJointPosition('Hand_L')")
        assert np.abs(np.array(got) - world[k, raw.skeleton.names.index("Hand_L")]).max() < 1e-3
    assert errors == []


def test_joints_are_coloured_by_the_reports_errors(browser, tmp_path):
    report = REPO_ROOT / "reports" / "body" / "test_found.json"  # the shipped model's test-split evaluation
    assert main(["view", str(DEMO_BVH), "--report", str(report), "-o", str(tmp_path / "err.html")]) == 0
    per_joint = json.loads(report.read_text())["per_joint"]
    page, errors = open_page(browser, tmp_path / "err.html")
    colours = {j: page.evaluate(f"perfcap.jointColor({json.dumps(j)})") for j in per_joint}
    worst = max(per_joint, key=lambda j: per_joint[j]["position_mm"]["mean"])
    best = min(per_joint, key=lambda j: per_joint[j]["position_mm"]["mean"])
    assert all(c is not None for c in colours.values())
    assert colours[worst][0] > colours[best][0] and colours[worst][1] <= colours[best][1]  # redder, no greener
    assert errors == []
    (tmp_path / "bad.json").write_text('{"per_joint": 3}')
    assert main(["view", str(DEMO_BVH), "--report", str(tmp_path / "bad.json"), "-o", str(tmp_path / "b.html")]) == 2


def test_markers_the_solve_dropped_are_told_from_those_it_used(browser, tmp_path):
    from perfcap.body.c3d import MarkerTake, map_to_layout, read_markers, write_markers
    from perfcap.body.solve import SolveConfig, load_solver, solve

    t = read_markers(shared_path("data", "mocap", "real", "85_02.c3d"))
    pos = t.positions[:120].copy()
    ghost = t.names.index(next(n for n in t.names if n.upper().endswith("LWRA")))
    pos[50:70, ghost] += [40.0, 0.0, 0.0]  # a marker swapped 40 cm off for 20 frames: the solve must drop it
    take = MarkerTake(t.names, pos, t.missing[:120], t.rate_hz)
    write_markers(tmp_path / "take.npz", take)
    assert main(["body", "solve", str(tmp_path / "take.npz"), "-o", str(tmp_path / "take.glb"), "--fp32"]) == 0
    solver = load_solver()
    inliers = solve(solver, *map_to_layout(take, solver.layout), t.rate_hz, SolveConfig(precision="fp32")).solution.inliers
    assert main(["view", str(tmp_path / "take.glb"), "--markers", str(tmp_path / "take.npz"),
                 "-o", str(tmp_path / "used.html")]) == 0
    page, errors = open_page(browser, tmp_path / "used.html")
    names = [n.split(":")[-1].upper() for n in take.names]
    for k in (10, 60):
        page.evaluate(f"perfcap.setFrame({k})")
        colours = page.evaluate(f"[...Array({len(names)}).keys()].map((i) => perfcap.markerUsed(i))")
        for n, got in zip(names, colours):
            if n in solver.layout.names:
                assert got == bool(inliers[k, solver.layout.names.index(n)]), (k, n)
            else:
                assert got is None
    page.evaluate("perfcap.setFrame(60)")
    assert page.evaluate(f"perfcap.markerUsed({ghost})") is False  # the ghost, drawn red
    assert errors == []


def test_landmarks_are_drawn_over_their_video(browser, tmp_path):
    import subprocess

    from perfcap.face.labels import load_labels

    clip = tmp_path / "clip.mp4"  # 3 s of the real face video, its stream copied
    subprocess.run(["ffmpeg", "-v", "error", "-y", "-i", str(shared_path("data", "face", "franck.mp4")), "-t", "3",
                    "-c", "copy", str(clip)], check=True)
    assert main(["face", "track", str(clip), "-o", str(tmp_path / "lm.csv")]) == 0
    assert main(["view", str(clip), "--landmarks", str(tmp_path / "lm.csv"), "-o", str(tmp_path / "lm.html")]) == 0
    lab = load_labels(tmp_path / "lm.csv")
    page, errors = open_page(browser, tmp_path / "lm.html")
    for k in (0, 30, int(lab.frames[-1])):
        assert page.evaluate(f"perfcap.setFrame({k})") == k  # the video seeked to frame k
        r = int(np.flatnonzero(lab.frames == k)[0])
        drawn = page.evaluate(f"[...Array({lab.n_points}).keys()].map((i) => perfcap.landmark(i))")
        assert np.abs(np.array(drawn) - lab.points[r]).max() < 1e-3, k  # pixels, as tracked
    assert errors == []
