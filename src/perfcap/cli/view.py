"""``perfcap view RESULT -o view.html``: thin CLI over :mod:`perfcap.anim.view`."""

from __future__ import annotations

from perfcap.cli.common import add_output, check_suffix


def cmd_view(a) -> int:
    from perfcap.anim.view import write_view

    check_suffix(a.output, (".html",))
    write_view(a.result, a.output, a.title, a.audio)
    print(f"wrote {a.output}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("view", help="one self-contained web page that plays a result (offline)")
    p.add_argument("result", help="a solved take or talking head as .glb/.gltf, or a .bvh")
    add_output(p, "the page (.html)", required=True)
    p.add_argument("--title", default=None, help="the page's title (default: the result's file name)")
    p.add_argument("--audio", default=None, help="a sound file to play with it (a talking head's line)")
    p.set_defaults(func=cmd_view)
