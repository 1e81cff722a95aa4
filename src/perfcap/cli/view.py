"""``perfcap view RESULT -o view.html``: thin CLI over :mod:`perfcap.view`."""

from __future__ import annotations

from perfcap.cli.common import add_output, check_suffix


def cmd_view(a) -> int:
    from perfcap.view import write_video_view, write_view

    check_suffix(a.output, (".html",))
    if a.landmarks:
        write_video_view(a.result, a.landmarks, a.output, a.title)
        print(f"wrote {a.output}")
        return 0
    markers = None
    if a.markers:
        import numpy as np

        from perfcap.body.c3d import read_markers

        take = read_markers(a.markers)
        markers = take.names, np.where(take.missing[..., None], np.nan, take.positions)
    write_view(a.result, a.output, a.title, a.audio, markers, a.beside, a.report)
    print(f"wrote {a.output}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("view", help="one self-contained web page that plays a result (offline)")
    p.add_argument("result", help="a solved take or talking head as .glb/.gltf, or a .bvh; or a video (.mp4) with --landmarks")
    add_output(p, "the page (.html)", required=True)
    p.add_argument("--title", default=None, help="the page's title (default: the result's file name)")
    p.add_argument("--audio", default=None, help="a sound file to play with it (a talking head's line)")
    p.add_argument("--beside", default=None,
                   help="a second result of the same take (e.g. a baseline's solve), drawn beside it in blue")
    p.add_argument("--landmarks", default=None,
                   help="the landmarks 'perfcap face track' wrote for the video RESULT (.csv, .json): drawn over it")
    p.add_argument("--report", default=None,
                   help="a 'perfcap body evaluate --report' JSON: each joint coloured by its mean position error")
    p.add_argument("--markers", default=None,
                   help="the marker take a solved take came from (.c3d, .trc, .csv, .npz): its markers drawn with it")
    p.set_defaults(func=cmd_view)
