"""One convention across the command line: every option documented, outputs named -o/--output
and prepared alike before anything loads, one type for --fps, the exit statuses, progress bars
only on a terminal (and none under --quiet), and no renderer noise on a successful run."""

import os
import re
import stat
import subprocess
import sys

import click
import pytest

from o3dtrack.cli import status
from o3dtrack.cli.main import cli
from o3dtrack.cli.options import OutputOption, camera_rate
from o3dtrack.io.recording import Recording

from conftest import run_cli

#: The commands whose results are files or folders (their -o/--output).
WRITERS = {"simulate", "record", "export-urdf", "calibrate", "cloud", "track", "monitor",
           "snapshot", "plot", "train graph", "train cnn", "demo", "bench generalise",
           "bench alarms", "bench report"}
#: What no help text may cite: files of the project's own development, which users do not have.
UNSHIPPED = re.compile(r"\bSPEC\b|SPEC\.md|STYLE\.md|\.\./shared")


def commands(command=cli, path=()):
    """(name, command, context) of the group and every command and subcommand under it."""
    ctx = click.Context(command, info_name=" ".join(("o3dtrack", *path)))
    yield " ".join(path) or "o3dtrack", command, ctx
    if isinstance(command, click.Group):
        for name in command.list_commands(ctx):
            yield from commands(command.get_command(ctx, name), (*path, name))


def shown_arguments(command, ctx):
    """The positional arguments the usage line shows (not an old form still taken)."""
    return [p for p in command.get_params(ctx)
            if isinstance(p, click.Argument) and p.get_usage_pieces(ctx)]


def test_the_walk_reaches_the_subcommands():
    names = {name for name, _, _ in commands()}
    assert {"train graph", "train cnn", "train monitor", "bench", "bench alarms",
            "bench report"} <= names and WRITERS <= names


def test_every_option_has_help_and_none_cites_an_unshipped_file():
    missing, cited = [], []
    for name, command, ctx in commands():
        if UNSHIPPED.search(command.help or ""):
            cited.append(f"{name}: its help")
        for param in command.get_params(ctx):
            if not isinstance(param, click.Option):
                continue
            where = f"{name} {'/'.join(param.opts)}"
            if not (param.help or "").strip():
                missing.append(where)
            elif UNSHIPPED.search(param.help):
                cited.append(where)
    assert not missing, f"options without help: {missing}"
    assert not cited, f"help that cites a file users do not have: {cited}"


def test_every_argument_is_named_in_its_commands_help():
    """click's options have help of their own; an argument is told of in the command's help,
    by the name the usage line gives it."""
    untold = []
    for name, command, ctx in commands():
        for argument in shown_arguments(command, ctx):
            metavar = argument.make_metavar(ctx).strip("[]").removesuffix("...").strip("[]")
            if metavar not in (command.help or ""):
                untold.append(f"{name} {metavar}")
    assert not untold, f"arguments the command's help does not mention: {untold}"


def test_what_a_command_writes_is_its_dash_o_output():
    named, positional = {}, []
    for name, command, ctx in commands():
        for param in command.get_params(ctx):
            if param.name == "output":
                named[name] = param.opts
            elif re.search(r"(^|_)out(put)?(_|$)", param.name or "") and \
                    (isinstance(param, click.Option) or param in shown_arguments(command, ctx)):
                positional.append(f"{name} {param.name}")
    assert not positional, f"outputs not named -o/--output: {positional}"
    assert WRITERS <= set(named), f"writers without -o/--output: {WRITERS - set(named)}"
    assert {name: opts for name, opts in named.items() if opts != ["-o", "--output"]} == {}


def test_every_output_is_prepared_alike():
    """Every -o/--output is output_option's, so each goes through prepare_output: missing folders
    made, a wrong kind of path refused in one line, before the command loads anything."""
    other = [name for name, command, ctx in commands() for param in command.get_params(ctx)
             if param.name == "output" and not isinstance(param, OutputOption)]
    assert not other, f"outputs made ready otherwise: {other}"


def test_fps_is_a_number_of_frames_per_second_everywhere():
    kinds = {name: type(param.type) for name, command, ctx in commands()
             for param in command.get_params(ctx) if param.name == "fps"}
    assert {"simulate", "record", "track", "monitor", "bench live"} <= set(kinds)
    assert {name: kind for name, kind in kinds.items()
            if kind not in (click.FloatRange, type(click.FLOAT))} == {}
    assert camera_rate(30.0) == 30 and isinstance(camera_rate(30.0), int)
    with pytest.raises(click.BadParameter, match="whole number"):
        camera_rate(29.97)


def test_a_realsense_rate_that_is_not_whole_is_refused_up_front(tmp_path):
    code, _, err = run_cli("record", "-o", tmp_path / "r", "--camera", "realsense",
                           "--robot", "virtual", "--fps", "29.97", check=False)
    assert code == status.USAGE and "whole number of frames per second" in err
    assert not (tmp_path / "r").exists()
    # before the model (which does not exist) is loaded
    code, _, err = run_cli("track", "realsense", "--calib", tmp_path / "none.json", "--model",
                           tmp_path / "none", "-o", tmp_path / "t.csv", "--fps", "29.97",
                           check=False)
    assert code == status.USAGE and "whole number of frames per second" in err


def test_the_old_positional_output_still_works_with_a_note(tmp_path):
    _, out, err = run_cli("simulate", tmp_path / "old", "--frames", 1, "--cameras", "left")
    assert len(Recording(tmp_path / "old" / "left")) == 1 and "wrote 1 frames" in out
    note = [line for line in err.splitlines() if "deprecated" in line]
    assert note == [f"o3dtrack: note: the output as a positional argument is deprecated and goes "
                    f"in the next release: use -o {tmp_path / 'old'}"]
    _, out, err = run_cli("simulate", "-o", tmp_path / "new", "--frames", 1, "--cameras", "left")
    assert "deprecated" not in err and len(Recording(tmp_path / "new" / "left")) == 1
    code, _, err = run_cli("simulate", tmp_path / "a", "-o", tmp_path / "b", check=False)
    assert code == status.USAGE and "give the output once" in err
    code, _, err = run_cli("simulate", "--frames", 1, check=False)
    assert code == status.USAGE and "Missing option '-o' / '--output'" in err
    _, help_text, _ = run_cli("simulate", "--help")
    assert help_text.startswith("Usage: o3dtrack simulate [OPTIONS]\n")  # the old form unshown


def test_missing_output_folders_are_made_and_a_wrong_kind_refused(tmp_path):
    urdf = tmp_path / "new" / "deeper" / "arm.urdf"
    run_cli("export-urdf", "-o", urdf)
    assert urdf.is_file() and (urdf.parent / "meshes").is_dir()
    run_cli("simulate", "-o", tmp_path / "a" / "b" / "run", "--frames", 1, "--cameras", "left")
    assert len(Recording(tmp_path / "a" / "b" / "run" / "left")) == 1
    (tmp_path / "file").write_text("")
    folder, file = tmp_path / "new", tmp_path / "file"
    for args, said in (
            (["export-urdf", "-o", folder], f"{folder} is a folder; the output here is a file "
                                            "(give its name)"),
            (["simulate", "-o", file], f"{file} is a file; the output here is a folder"),
            (["simulate", "-o", file / "run"], f"{file / 'run'}: {file} is a file, not a folder")):
        code, _, err = run_cli(*args, check=False)
        assert code == status.BAD_INPUT and err.strip().splitlines() == [f"o3dtrack: error: {said}"]


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0,
                    reason="root writes anywhere")
def test_an_output_in_a_folder_without_write_permission_is_refused(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        code, _, err = run_cli("export-urdf", "-o", locked / "sub" / "arm.urdf", check=False)
    finally:
        locked.chmod(stat.S_IRWXU)
    assert code == status.BAD_INPUT and "permission denied" in err and len(err.splitlines()) == 1


def test_outputs_are_checked_before_any_model_is_loaded(tmp_path):
    """A wrong output is said at once, not after the model and the calibration (which here do
    not even exist) have loaded."""
    (tmp_path / "dir.csv").mkdir()
    code, _, err = run_cli("track", tmp_path / "no-recording", "--calib", tmp_path / "none.json",
                           "--model", tmp_path / "no-model", "-o", tmp_path / "dir.csv",
                           check=False)
    assert code == status.BAD_INPUT and "dir.csv is a folder" in err
    (tmp_path / "model").write_text("")
    code, _, err = run_cli("train", "graph", "--train", tmp_path / "no-recording", "--calib",
                           tmp_path / "none.json", "-o", tmp_path / "model", check=False)
    assert code == status.BAD_INPUT and "model is a file" in err


def test_the_exit_statuses(tmp_path, monkeypatch):
    import o3dtrack.sim.simulate

    code, _, err = run_cli("simulate", "-o", tmp_path / "x", "--cameras", "top", check=False)
    assert code == status.BAD_INPUT == 1 and err.startswith("o3dtrack: error: unknown camera top")
    code, _, err = run_cli("simulate", "-o", tmp_path / "x", "--no-such-option", check=False)
    assert code == status.USAGE == 2 and "No such option" in err and "--no-such-option" in err

    def bug(*args, **kwargs):
        raise RuntimeError("a bug")

    monkeypatch.setattr(o3dtrack.sim.simulate, "simulate_run", bug)
    code, _, err = run_cli("simulate", "-o", tmp_path / "x", check=False)
    assert code == status.INTERNAL == 70
    assert err.strip().splitlines() == ["o3dtrack: internal error: RuntimeError: a bug (rerun "
                                        "with O3DTRACK_DEBUG=1 for the traceback, and please "
                                        "report it)"]

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(o3dtrack.sim.simulate, "simulate_run", interrupted)
    code, _, err = run_cli("simulate", "-o", tmp_path / "x", check=False)
    assert code == status.INTERRUPTED == 130 and err.strip() == "o3dtrack: interrupted"
    assert (status.ALARM, status.TERMINATED) == (3, 143)


def test_a_bug_outside_any_command_is_one_line_and_status_70():
    code = ("from o3dtrack.cli import main\nfrom o3dtrack.cli.main import cli\n"
            "def bug(*args, **kwargs):\n    raise RuntimeError('before the command')\n"
            "cli.main = bug\nmain()")
    env = {k: v for k, v in os.environ.items() if k != "O3DTRACK_DEBUG"}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert result.returncode == status.INTERNAL and "Traceback" not in result.stderr
    assert result.stderr.strip() == ("o3dtrack: internal error: RuntimeError: before the command "
                                     "(rerun with O3DTRACK_DEBUG=1 for the traceback, and please "
                                     "report it)")


def _o3dtrack(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "o3dtrack", *map(str, args)], **kwargs)


def test_no_carriage_return_reaches_a_log(tmp_path):
    """stderr to a file or a pipe: no progress bar, so no \\r in the log."""
    result = _o3dtrack("simulate", "-o", tmp_path / "run", "--frames", 3, capture_output=True)
    assert result.returncode == 0 and b"wrote 3 frames" in result.stdout
    assert b"\r" not in result.stderr and result.stderr.strip() == b""


@pytest.mark.skipif(sys.platform == "win32", reason="no pseudo-terminals")
def test_progress_is_drawn_on_a_terminal_and_quiet_leaves_it_out(tmp_path):
    import fcntl
    import pty
    import struct
    import termios

    def stderr_on_a_terminal(*args):
        leader, follower = pty.openpty()
        # a terminal of 24 rows of 100 columns: tqdm draws nothing in one of no width
        fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
        with os.fdopen(leader, "rb", buffering=0) as terminal:
            process = subprocess.Popen([sys.executable, "-m", "o3dtrack", *map(str, args)],
                                       stdout=subprocess.PIPE, stderr=follower)
            os.close(follower)
            seen = b""
            while True:
                try:
                    chunk = terminal.read(4096)
                except OSError:  # the process closed its end
                    break
                if not chunk:
                    break
                seen += chunk
            assert process.wait(timeout=120) == 0
            process.stdout.close()
        return seen.decode(errors="replace")

    drawn = stderr_on_a_terminal("simulate", "-o", tmp_path / "a", "--frames", 3)
    assert "simulate squares" in drawn and "3/3" in drawn and "\r" in drawn
    assert stderr_on_a_terminal("-q", "simulate", "-o", tmp_path / "b", "--frames", 3) == ""


def test_quiet_leaves_out_the_notes_and_keeps_the_results(rig_runs, tmp_path):
    args = ["calibrate", rig_runs / "hold" / "left", "--background", rig_runs / "train" / "left",
            "--frames", 6]
    _, out, err = run_cli(*args, "-o", tmp_path / "a.json")
    assert "fitting the background subtractor" in err and "residual" in out
    _, quiet_out, quiet_err = run_cli("--quiet", *args, "-o", tmp_path / "b.json")
    assert quiet_err == "" and quiet_out.replace("b.json", "a.json") == out


def test_a_successful_snapshot_and_cloud_leave_stderr_empty(rig_runs, left_model, tmp_path):
    """No line of Open3D's, Mesa's EGL or libwayland's (XDG_RUNTIME_DIR) on a run that went
    well, with a bare environment as under cron or ssh."""
    calib, _ = left_model
    env = {k: v for k, v in os.environ.items() if k != "XDG_RUNTIME_DIR"}
    run = rig_runs / "test" / "left"
    for args, made in ((["snapshot", run, "--calib", calib, "-o", tmp_path / "s.png", "--size",
                         "160x120"], tmp_path / "s.png"),
                       (["cloud", run, "--calib", calib, "-o", tmp_path / "new" / "arm.ply"],
                        tmp_path / "new" / "arm.ply")):
        result = _o3dtrack(*args, capture_output=True, text=True, env=env)
        assert result.returncode == 0 and made.stat().st_size > 1000, result.stderr
        assert result.stderr == ""


def test_the_renderer_gets_a_private_runtime_folder_where_there_is_none(tmp_path, monkeypatch):
    from o3dtrack.report.snapshots import private_runtime_dir

    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    folder = private_runtime_dir()
    info = os.stat(folder)
    assert os.environ["XDG_RUNTIME_DIR"] == folder and os.path.isabs(folder)
    assert stat.S_ISDIR(info.st_mode) and info.st_uid == os.getuid() and not info.st_mode & 0o077
    own = tmp_path / "runtime"
    own.mkdir(mode=0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(own))
    assert private_runtime_dir() == str(own)  # a valid one is kept
    (tmp_path / "shared").mkdir(mode=0o777)
    (tmp_path / "shared").chmod(0o777)
    for invalid in ("relative/path", str(tmp_path / "missing"), str(tmp_path / "shared")):
        monkeypatch.setenv("XDG_RUNTIME_DIR", invalid)
        assert private_runtime_dir() not in (invalid, str(own))
