"""One CLI convention over every stage (issue 13): the same flag for the same idea, help with defaults on every
option, unknown output suffixes refused with the known ones, one wording for a missing input, ``--version``."""

import argparse
import os
import subprocess
import sys

import pytest

from perfcap.cli.main import bash_completion, build_parser, main, walk

PARSER = build_parser()
COMMANDS = {path: p for path, p in walk(PARSER) if len(path) == 2 and path[0] != "completion"}
# the old spellings: kept (hidden) only where they mean what the new one does
FORBIDDEN = {"--out", "--json", "--bf16", "--no-bf16", "--no-aug", "--frames", "--stop"}
# commands without a main output of their own (they train into a checkpoint named by a config, print a table,
# or their main output is a report)
NO_OUTPUT = {("body", "train"), ("body", "evaluate"), ("body", "evaluate-gaps"), ("body", "layout-check"),
             ("speech", "evaluate"), ("face", "evaluate"), ("face", "evaluate-rig")}


def _visible(p: argparse.ArgumentParser):
    return [a for a in p._actions if a.help != argparse.SUPPRESS and not isinstance(a, argparse._HelpAction)]


def _option(p: argparse.ArgumentParser, flag: str):
    return next((a for a in p._actions if flag in a.option_strings), None)


def test_every_command_is_walked():
    assert {("body", "solve"), ("body", "solve-batch"), ("face", "track"), ("face", "train"), ("speech", "animate"),
            ("speech", "train"), ("speech", "finetune"), ("speech", "generate-data")} <= set(COMMANDS)
    assert len(COMMANDS) >= 20


def test_every_option_and_positional_has_help_and_shows_its_default():
    for path, p in walk(PARSER):
        text = p.format_help()
        for a in _visible(p):
            where = f"{' '.join(path)} {'/'.join(a.option_strings) or a.dest}"
            assert a.help and a.help.strip(), f"no help: {where}"
            if isinstance(a, argparse._SubParsersAction):
                assert all(c.help for c in a._choices_actions), f"a command without help under {where}"
                continue
            has_default = a.default not in (None, False, argparse.SUPPRESS) and not a.required
            if has_default:
                shown = p.formatter_class(prog="x")._get_help_string(a)
                assert "default" in shown, f"default not shown: {where}"
        assert "(default: None)" not in text, path


def test_no_forbidden_spelling_is_visible():
    for path, p in walk(PARSER):
        for a in _visible(p):
            bad = FORBIDDEN & set(a.option_strings)
            assert not bad, f"{' '.join(path)}: {bad}"


def test_main_output_is_dash_o_output():
    for path, p in COMMANDS.items():
        a = _option(p, "--output")
        if path in NO_OUTPUT:
            continue
        assert a is not None and "-o" in a.option_strings and a.help != argparse.SUPPRESS, path


def test_reports_plots_threads_precision_frames_share_one_spelling():
    cores = os.cpu_count() or 1
    seen = set()
    for path, p in COMMANDS.items():
        for a in _visible(p):
            seen |= set(a.option_strings)
            if "--threads" in a.option_strings:
                assert a.default == cores, path
            if "--fp32" in a.option_strings:
                assert isinstance(a, argparse._StoreTrueAction), path
            if "--max-frames" in a.option_strings:
                assert a.type is int, path
        names = {s for a in _visible(p) for s in a.option_strings}
        assert not (names & {"--no-aug", "--augment"}), path
        assert not any(n.startswith("--json") for n in names), path
    assert {"--report", "--plot", "--fp32", "--max-frames", "--threads", "--no-augment", "-o"} <= seen
    for path in (("face", "evaluate"), ("speech", "evaluate"), ("body", "evaluate"), ("body", "solve")):
        assert _option(COMMANDS[path], "--report").help != argparse.SUPPRESS, path


def test_old_spellings_still_parse_where_kept():
    a = PARSER.parse_args(["speech", "train", "--out", "r", "--no-aug"])  # abbreviations of the new names
    assert a.output == "r" and a.no_augment
    a = PARSER.parse_args(["face", "evaluate", "v.mp4", "--json", "r.json", "--no-bf16"])
    assert a.report == "r.json" and a.fp32
    a = PARSER.parse_args(["speech", "evaluate", "-o", "r.json"])
    assert a.report == "r.json"
    a = PARSER.parse_args(["body", "solve-batch", "t.c3d", "--out", "d"])
    assert a.output == "d"


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == "perfcap 0.1.0"


def test_bash_completion_lists_commands_and_options(tmp_path):
    script = bash_completion(PARSER)
    assert "complete -o default -F _perfcap perfcap" in script
    assert '["perfcap body"]="prepare train solve' in script and "--max-frames" in script
    assert "--json" not in script and "--stop" not in script  # hidden spellings are not offered
    f = tmp_path / "c.sh"
    f.write_text(script)
    assert subprocess.run(["bash", "-n", str(f)]).returncode == 0
    r = subprocess.run(["bash", "-c", f'source {f}; COMP_WORDS=(perfcap body sol); COMP_CWORD=2; _perfcap; '
                                      'echo "${COMPREPLY[@]}"'], capture_output=True, text=True)
    assert r.stdout.split() == ["solve", "solve-batch"], r.stderr
    r = subprocess.run(["bash", "-c", f'source {f}; COMP_WORDS=(perfcap face track v.mp4 --max); COMP_CWORD=4; '
                                      '_perfcap; echo "${COMPREPLY[@]}"'], capture_output=True, text=True)
    assert r.stdout.split() == ["--max-frames"], r.stderr


def _fails(argv, capsys, *expected):
    assert main([str(x) for x in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("perfcap: error: ") and "Traceback" not in err, err
    for e in expected:
        assert e in err, err
    return err


@pytest.fixture
def inputs(tmp_path):
    """Input files that exist (their content is never read: every check here comes first)."""
    names = ("take.c3d", "take.bvh", "line.wav", "video.mp4", "labels.npz", "model.pt")
    for n in names:
        (tmp_path / n).write_bytes(b"x")
    return {n: tmp_path / n for n in names}


def test_unknown_output_suffix_lists_the_known_ones(tmp_path, inputs, capsys):
    t = inputs
    for argv, known in (
        (["body", "solve", t["take.c3d"], "-o", tmp_path / "x.txt"], "(known: .bvh, .bvh.gz, .glb, .gltf, .usd, .usda, .usdc, .fbx)"),
        (["body", "solve", t["take.c3d"], "-o", tmp_path / "x.bvh", "--preview", tmp_path / "p.avi"],
         "(known: .mp4, .gif)"),
        (["body", "preview", t["take.bvh"], "-o", tmp_path / "x.webm"], "(known: .mp4, .gif)"),
        (["body", "evaluate", "--takes", t["take.bvh"], "--plot", tmp_path / "e.jpeg"], "(known: .png, .pdf, .svg)"),
        (["face", "track", t["video.mp4"], "--model", t["model.pt"], "-o", tmp_path / "x.tsv"],
         "(known: .csv, .json)"),
        (["face", "label", t["video.mp4"], "-o", tmp_path / "x.xml"], "(known: .csv, .csv.gz, .json, .npz, .pts"),
        (["speech", "animate", t["line.wav"], "-o", tmp_path / "x.xyz"], "(known: .json, .csv, .tsv"),
        (["speech", "preview", t["line.wav"], "-o", tmp_path / "x.gif"], "(known: .mp4)"),
        (["speech", "align", t["line.wav"], "--transcript", "hi", "-o", tmp_path / "x.txt"], "(known: .json)"),
    ):
        _fails(argv, capsys, "unknown output suffix", known)
    assert not list(tmp_path.glob("x.*"))


def test_missing_input_is_worded_once(tmp_path, inputs, capsys):
    nope = tmp_path / "nope"
    for argv, missing in (
        (["body", "solve", f"{nope}.c3d", "-o", tmp_path / "x.bvh"], f"{nope}.c3d: no such file"),
        (["body", "solve", inputs["take.c3d"], "-o", tmp_path / "x.bvh", "--actor", f"{nope}.json"],
         f"{nope}.json: no such file"),
        (["body", "preview", f"{nope}.bvh", "-o", tmp_path / "x.mp4"], f"{nope}.bvh: no such file"),
        (["body", "solve-batch", f"{nope}.c3d", "-o", tmp_path / "out"], f"{nope}.c3d: no such file"),
        (["face", "track", f"{nope}.mp4", "-o", tmp_path / "x.csv"], f"{nope}.mp4: no such file"),
        (["face", "train", inputs["video.mp4"], "--labels", f"{nope}.npz"], f"{nope}.npz: no such file"),
        (["face", "evaluate", f"{nope}.mp4"], f"{nope}.mp4: no such file"),
        (["speech", "animate", f"{nope}.wav", "-o", tmp_path / "x.json"], f"{nope}.wav: no such file"),
        (["speech", "animate", inputs["line.wav"], "--model", f"{nope}.pt", "-o", tmp_path / "x.json"],
         f"{nope}.pt: no such file"),
        (["speech", "align", f"{nope}.wav", "--transcript", "hi", "-o", tmp_path / "x.json"],
         f"{nope}.wav: no such file"),
        (["speech", "train", "--data", nope, "-o", tmp_path / "run"], f"{nope}: no such folder"),
        (["speech", "finetune", "--lines", nope, "-o", tmp_path / "run"], f"{nope}: no such folder"),
        (["speech", "evaluate", "--data", nope], f"{nope}: no such folder"),
    ):
        _fails(argv, capsys, missing)
    assert not (tmp_path / "run").exists()


def test_unwritable_output_is_one_error(tmp_path, inputs, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")  # a file where the output's folder should be: no one, root included, can write there
    for argv in (["body", "solve", inputs["take.c3d"], "-o", blocker / "x.bvh"],
                 ["speech", "say", "Hi.", "-o", blocker / "x.json"]):
        _fails(argv, capsys, f"cannot write {blocker / 'x.'}")


def test_help_is_torch_free_for_every_stage():
    code = ("import sys, contextlib, io\nfrom perfcap.cli.main import main\n"
            "for a in (['--help'], ['body', '--help'], ['face', 'track', '--help'], ['speech', 'train', '--help'],"
            " ['completion', 'bash']):\n"
            "    with contextlib.redirect_stdout(io.StringIO()):\n"
            "        try: main(a)\n        except SystemExit: pass\n"
            "assert 'torch' not in sys.modules, 'torch imported for --help'\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


ENTRY = ("import atexit, sys, threading, time\n"
         "from pathlib import Path\n"
         "out = Path(sys.argv[1])\n"
         "atexit.register(lambda: out.with_suffix('.atexit').write_text('ran'))\n"
         "if sys.argv[2] == 'thread':\n"
         "    threading.Thread(target=lambda: (time.sleep(0.3), out.with_suffix('.thread').write_text('done'))).start()\n"
         "sys.argv = ['perfcap', *sys.argv[3:]]\n"
         "from perfcap.cli.main import run\n"
         "run()\n")


@pytest.mark.parametrize("thread", ["none", "thread"])
def test_the_entry_points_quick_exit_keeps_output_status_exit_handlers_and_threads(tmp_path, thread):
    """``run`` skips the interpreter's teardown: what was printed still arrives through a pipe, the exit
    status is the command's, exit handlers run, and a thread the interpreter would wait for is waited for."""
    base = tmp_path / "probe"
    ok = subprocess.run([sys.executable, "-c", ENTRY, str(base), thread, "--version"], capture_output=True, text=True)
    assert ok.returncode == 0 and ok.stdout.startswith("perfcap ")
    assert base.with_suffix(".atexit").read_text() == "ran"
    assert base.with_suffix(".thread").exists() == (thread == "thread")
    bad = subprocess.run([sys.executable, "-c", ENTRY, str(base), "none", "body", "solve", str(tmp_path / "no.c3d"),
                          "-o", str(tmp_path / "o.bvh")], capture_output=True, text=True)
    assert bad.returncode == 2 and "no.c3d: no such file" in bad.stderr and "Traceback" not in bad.stderr
