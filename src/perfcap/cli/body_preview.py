"""``perfcap body preview`` and ``perfcap body demo``: synthesize markers on a take, corrupt, look at them."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from perfcap.cli.common import VIDEO, check_suffix, positive, require_file
from perfcap.errors import no_such

DEMO_TAKE = Path(__file__).resolve().parents[1] / "data" / "demo" / "demo_take.bvh"


def synthesize(bvh_path: str | Path, layout_path: str | None, noise: str, seed: int, max_frames: int | None):
    """Read a take, put sampled markers on it and corrupt them; plain arrays out."""
    import torch

    from perfcap.anim.bvh import read_bvh
    from perfcap.anim.skeleton import fk
    from perfcap.body.corrupt import corrupt_sequence
    from perfcap.body.layout import read_layout
    from perfcap.body.synth import lbs_layout, sample_marker_config

    bvh = read_bvh(bvh_path)
    layout = read_layout(layout_path).for_skeleton(bvh.skeleton.names)
    rot, pos = bvh.local_pose()
    if max_frames:
        rot, pos = rot[:max_frames], pos[:max_frames]
    g_rot, g_pos = fk(rot, pos, bvh.skeleton.parents)
    z = sample_marker_config(layout, 1, torch.Generator().manual_seed(seed))[0].double().numpy()
    clean = lbs_layout(g_rot, g_pos, layout, z)
    x, occ = corrupt_sequence(torch.as_tensor(clean), noise, seed)
    return bvh, layout, g_pos, clean, x.numpy(), occ.numpy(), z


def run(args: argparse.Namespace) -> int:
    from perfcap.body.preview import render_preview

    require_file(args.take)
    if args.layout:
        require_file(args.layout)
    check_suffix(args.output, VIDEO)
    positive("--max-frames", args.max_frames)
    bvh, layout, g_pos, clean, x, occ, _ = synthesize(args.take, args.layout, args.noise, args.seed, args.max_frames)
    out = render_preview(bvh.skeleton, g_pos, clean, x, occ, layout.names, args.output, fps=bvh.fps,
                         show_names=args.names, inputs=[args.take], title=f"{Path(args.take).name} noise={args.noise}")
    print(f"wrote {out} ({g_pos.shape[0]} frames, {occ.mean() * 100:.1f} % markers occluded)")
    return 0


def run_demo(args: argparse.Namespace) -> int:
    """Built-in take -> markers -> corruption -> preview; then solve the corrupted markers and compare."""
    from perfcap.body.c3d import MarkerTake, write_markers
    from perfcap.body.preview import render_preview
    from perfcap.body.solve import DEFAULT_MODEL, load_solver, solve

    out = Path(args.output)
    model = Path(args.model) if args.model else DEFAULT_MODEL
    if not model.exists():
        raise no_such(model, hint="the solver model to solve the demo with")
    from perfcap.anim.io import check_output

    check_output(out / "solved.bvh")  # the folder, made (or the one error when it cannot be)
    bvh, layout, g_pos, clean, x, occ, _ = synthesize(DEMO_TAKE, None, args.noise, args.seed, None)
    missing = occ.copy()
    take = MarkerTake(names=list(layout.names), positions=np.where(missing[..., None], 0.0, x),
                      missing=missing, rate_hz=bvh.fps)
    write_markers(out / "demo_markers.npz", take)
    render_preview(bvh.skeleton, g_pos, clean, x, occ, layout.names, out / "markers.mp4", fps=bvh.fps,
                   title=f"demo take, noise={args.noise}")
    print(f"wrote {out / 'demo_markers.npz'} and {out / 'markers.mp4'} "
          f"({x.shape[0]} frames, {occ.mean() * 100:.1f} % occluded)")
    solver = load_solver(model)
    # Solved as 'perfcap body solve' solves a user's take: from the markers alone, the marker
    # configuration found on the take (the demo knows the true one, ``z``; a user does not).
    sol = solve(solver, x, missing, bvh.fps, out=out / "solved.bvh").solution
    err_mm = np.linalg.norm(sol.global_pos - g_pos, axis=-1)[:, solver.joints] * 10
    render_preview(sol.skeleton, sol.global_pos, clean, x, occ, layout.names, out / "solved.mp4", fps=bvh.fps,
                   title="solved skeleton over the corrupted markers")
    print(f"wrote {out / 'solved.bvh'} and {out / 'solved.mp4'}: joint position error against the take "
          f"mean {err_mm.mean():.1f} mm, p99 {np.percentile(err_mm, 99):.1f} mm (markers only, the marker "
          "configuration found by the solve, as for a user's take)")
    return 0
