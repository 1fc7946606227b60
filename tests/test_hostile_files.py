"""Hostile files: a log folder, a mission log, a tlog or a mission file made by an attacker (an archive
someone sent, a folder shared with another user) given to the real commands as a user would
(`python -m gcs.cli ...` as subprocesses, loopback only).

The contract (issue 18, "Files are data, never paths or code"): every hostile file gets a clear error
naming the file and the key (exit 2) or a clean run; no traceback, no hang (a stream that would wait
forever is bounded by the subprocess timeout, and must exit with its message well before it), and
nothing outside the chosen folder is touched (a symlink's target, another run's tlog, a secret file).
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "missions" / "paper.toml"
PRECIOUS = "precious: must not be overwritten\n"


def gcs(*args: str | Path, timeout: float = 240, umask: int | None = None,
        address_space: int | None = None) -> subprocess.CompletedProcess[str]:
    """`gcs ARGS` as a user runs it, from the repository (bounded: a hang fails the test, it never waits;
    address_space: a limit on its memory [bytes], so that a reader that takes a file whole fails alone)."""
    env = dict(os.environ, COLUMNS="200")

    def limits() -> None:
        if umask is not None:
            os.umask(umask)
        if address_space is not None:
            resource.setrlimit(resource.RLIMIT_AS, (address_space, address_space))

    try:
        return subprocess.run([sys.executable, "-m", "gcs.cli", *map(str, args)], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL,
                              preexec_fn=limits)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"gcs {' '.join(map(str, args))} did not exit within {timeout} s (output: {exc.stdout!r} "
                    f"{exc.stderr!r})")


def refused(res: subprocess.CompletedProcess[str], *names: str) -> str:
    """The error of a command that refused its input: exit 2, no traceback, the names in the message."""
    out = res.stdout + res.stderr
    text = " ".join(out.split())  # rich wraps long lines
    assert "Traceback" not in out, out[-3000:]
    assert res.returncode == 2, (res.returncode, out[-3000:])
    for name in names:
        assert name in text, (name, text[-2000:])
    return text


@pytest.fixture(scope="module")
def base_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A genuine offline log of the paper's mission (5 steps)."""
    d = tmp_path_factory.mktemp("base") / "run"
    res = gcs("simulate", PAPER, "--duration", "0.2", "--log", d, "--quiet")
    assert res.returncode == 0, res.stderr
    return d


def copy_log(base: Path, where: Path) -> Path:
    d = where / "run"
    shutil.copytree(base, d)
    return d


# --- 1. a log folder whose files are symlinks, or a folder that is not a log --------------------------------
def _victim(tmp_path: Path) -> Path:
    v = tmp_path / "outside" / "victim.txt"
    v.parent.mkdir()
    v.write_text(PRECIOUS)
    return v


@pytest.mark.parametrize("name", ["mission.jsonl", "mission.tlog", "agent-sim.log", "sim-mission.toml"])
def test_run_refuses_a_log_folder_of_symlinks(tmp_path, name):
    """`gcs run --sim --log DIR` where DIR/NAME points outside: on main the target was overwritten."""
    victim = _victim(tmp_path)
    d = tmp_path / "run"
    d.mkdir()
    (d / name).symlink_to(victim)
    res = gcs("run", PAPER, "--sim", "--duration", "0.2", "--log", d, "--quiet")
    refused(res, name, "symbolic link")
    assert victim.read_text() == PRECIOUS
    assert sorted(p.name for p in d.iterdir()) == [name]  # nothing else written either


def test_simulate_refuses_a_symlinked_mission_log(tmp_path):
    victim = _victim(tmp_path)
    d = tmp_path / "run"
    d.mkdir()
    (d / "mission.jsonl").symlink_to(victim)
    refused(gcs("simulate", PAPER, "--duration", "0.1", "--log", d, "--quiet"), "mission.jsonl", "symbolic link")
    assert victim.read_text() == PRECIOUS


def test_resim_from_an_archive_refuses_its_symlinks(base_log, tmp_path):
    """An archive unpacked: run/ (a real log) beside run-resim/ (resim's default output) whose
    mission.jsonl points outside."""
    victim = _victim(tmp_path)
    src = copy_log(base_log, tmp_path)
    out = tmp_path / "run-resim"
    out.mkdir()
    (out / "mission.jsonl").symlink_to(victim)
    refused(gcs("replay", src, "--resim", "--quiet"), "mission.jsonl", "symbolic link")
    assert victim.read_text() == PRECIOUS


def test_plot_never_writes_through_a_symlink(base_log, tmp_path):
    victim = _victim(tmp_path)
    out = tmp_path / "figures"
    out.mkdir()
    (out / "fig3_cost.png").symlink_to(victim)
    refused(gcs("plot", base_log, "--out", out, timeout=120), "fig3_cost.png", "symbolic link")
    assert victim.read_text() == PRECIOUS


def test_a_folder_that_is_not_a_log_is_not_written(tmp_path):
    d = tmp_path / "photos"
    d.mkdir()
    (d / "holiday.jpg").write_text(PRECIOUS)
    refused(gcs("simulate", PAPER, "--duration", "0.1", "--log", d, "--quiet"), str(d), "not a mission log")
    assert sorted(p.name for p in d.iterdir()) == ["holiday.jpg"]


def test_a_log_of_ours_is_written_again(base_log, tmp_path):
    """The other side of the rule: a run directory of this product is overwritten as before."""
    d = copy_log(base_log, tmp_path)
    (d / "notes.txt").write_text("mine")
    res = gcs("simulate", PAPER, "--duration", "0.1", "--log", d, "--quiet")
    assert res.returncode == 0, res.stderr
    assert len((d / "mission.jsonl").read_text().splitlines()) == 1 + 3
    assert (d / "notes.txt").read_text() == "mine"


def test_a_pipe_for_a_mission_log_is_refused_not_waited_on(tmp_path):
    """A FIFO named mission.jsonl: on main `gcs plot` and `replay --rerun` blocked forever opening it."""
    d = tmp_path / "run"
    d.mkdir()
    os.mkfifo(d / "mission.jsonl")
    refused(gcs("plot", d, "--out", tmp_path / "fig", timeout=60), "mission.jsonl", "not a regular file")


# --- 2. the header's tlog is a bare name in the log's folder ----------------------------------------------
def _frame(seq: int) -> bytes:
    """A MAVLink 2 HEARTBEAT frame of system 1 (the checksum is not looked at by the stream)."""
    payload = bytes(9)
    return bytes([0xFD, len(payload), 0, 0, seq & 0xFF, 1, 1, 0, 0, 0]) + payload + b"\0\0"


def write_tlog(path: Path, stamps_us: list[int]) -> Path:
    path.write_bytes(b"".join(struct.pack(">Q", us) + _frame(k) for k, us in enumerate(stamps_us)))
    return path


def set_header(d: Path, **keys: object) -> None:
    lines = (d / "mission.jsonl").read_text().splitlines(keepends=True)
    header = json.loads(lines[0])
    header.update(keys)
    lines[0] = json.dumps(header, separators=(",", ":")) + "\n"
    (d / "mission.jsonl").write_text("".join(lines))


@pytest.mark.parametrize("tlog", ["../other/mission.tlog", "/tmp/x.tlog", "..", "sub/mission.tlog"])
def test_stream_takes_the_header_tlog_only_as_a_name(base_log, tmp_path, tlog):
    """On main the header's tlog was a path: another run's tlog was streamed."""
    d = copy_log(base_log, tmp_path)
    other = tmp_path / "other"
    other.mkdir()
    write_tlog(other / "mission.tlog", [1_700_000_000_000_000, 1_700_000_000_010_000])
    set_header(d, tlog=tlog)
    res = gcs("replay", d, "--stream", "--to", "udpout:127.0.0.1:9", "--quiet", timeout=60)
    refused(res, "mission.jsonl", "tlog")


def test_header_tlog_never_opens_a_file_outside(base_log, tmp_path):
    """`tlog: ../../../../etc/shadow`: on main the file was opened and its first byte echoed in the error."""
    d = copy_log(base_log, tmp_path)
    secret = tmp_path / "shadow"
    secret.write_text("root:$6$rounds=5000$0123456789abcdef$hash:19000:0:99999:7:::\n")
    set_header(d, tlog="../" * 8 + str(secret).lstrip("/"))
    text = refused(gcs("replay", d, "--stream", "--to", "udpout:127.0.0.1:9", "--quiet", timeout=60), "tlog")
    assert "byte 0x" not in text and "$6$" not in text  # main: "no MAVLink frame (byte 0x72)"


# --- 3. a mission file with a 5000-digit integer, and one validation for every command -----------------------
@pytest.fixture(scope="module")
def long_integer(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("mission") / "long.toml"
    p.write_text(PAPER.read_text().replace("duration = 60.0", "duration = " + "9" * 5000, 1))
    return p


@pytest.mark.parametrize("command", [["simulate"], ["run", "--sim"], ["check"], ["agent", "--id", "0"]])
def test_a_5000_digit_integer_is_refused_by_every_command(long_integer, command):
    res = gcs(command[0], long_integer, *command[1:], timeout=120)
    refused(res, str(long_integer), "mission.duration", "5000 digits")


def test_simulate_refuses_what_run_refuses(tmp_path):
    """[vehicles] sysids = [1, 1, 2, 3]: gcs run refused it, gcs simulate flew it."""
    p = tmp_path / "dup.toml"
    p.write_text(PAPER.read_text() + "\n[vehicles]\nsysids = [1, 1, 2, 3]\n")
    refused(gcs("simulate", p, "--duration", "0.1", "--quiet"), "vehicles.sysids", "unique")
    refused(gcs("check", p), "vehicles.sysids", "unique")


# --- 4. log lines that break the schema --------------------------------------------------------------------
def _step_line(d: Path) -> tuple[list[str], int, dict]:
    """The log's lines, and the index and record of its second step line."""
    lines = (d / "mission.jsonl").read_text().splitlines(keepends=True)
    k = [i for i, line in enumerate(lines) if json.loads(line)["type"] == "step"][1]
    return lines, k, json.loads(lines[k])


def _hostile(d: Path, how: str) -> str:
    """Make the second step line or the header of d's mission log hostile; what the error must name."""
    lines, k, step = _step_line(d)
    key = how
    if how == "agents":
        step["agents"] = "x"
        lines[k] = json.dumps(step) + "\n"
        key = "agents = 'x'"
    elif how == "t":
        step["t"] = "0.05"
        lines[k] = json.dumps(step) + "\n"
        key = "t = '0.05'"
    elif how == "x":
        step["agents"][0]["x"] = 1.5
        lines[k] = json.dumps(step).replace('"x": 1.5', '"x": 1e400') + "\n"
        key = "agents[0].x = inf"
    elif how == "active":
        step["agents"][1]["active"] = "yes"
        lines[k] = json.dumps(step) + "\n"
        key = "agents[1].active = 'yes'"
    elif how == "array":
        lines[k] = "[1, 2, 3]\n"
        key = "list"
    elif how == "nested":
        lines[0] = '{"type":"header","schema":1,"mission":' + "[" * 100_000 + "]" * 100_000 + "}\n"
        key = "depth"
    elif how == "mission":  # plot read log.mission["mission"]["name"]: a KeyError traceback on main
        header = json.loads(lines[0])
        header["mission"] = {"cbf": {"enabled": True}}
        lines[0] = json.dumps(header, separators=(",", ":")) + "\n"
        key = "the header's mission"
    elif how == "ids":  # a step whose agents are not the first step's
        step["agents"][0]["id"] = 7
        lines[k] = json.dumps(step) + "\n"
        key = "ids differ"
    elif how == "huge":
        header = json.loads(lines[0])
        header["pad"] = "x" * (5 << 20)
        lines[0] = json.dumps(header, separators=(",", ":")) + "\n"
        key = "bytes"
    (d / "mission.jsonl").write_text("".join(lines))
    return key


HOW = ["agents", "t", "x", "active", "array", "nested", "mission", "ids", "huge"]


@pytest.mark.parametrize("how", HOW)
@pytest.mark.parametrize("command", ["rerun", "resim", "plot"])
def test_log_lines_against_the_schema(base_log, tmp_path, how, command):
    d = copy_log(base_log, tmp_path)
    key = _hostile(d, how)
    if command == "plot":
        res = gcs("plot", d, "--out", tmp_path / "fig", timeout=120)
    else:
        res = gcs("replay", d, f"--{command}", "--log", tmp_path / "out", "--quiet", timeout=120)
    refused(res, "mission.jsonl", key)


# --- 5. a tlog stamped 1e15 us on ------------------------------------------------------------------------
def test_stream_refuses_a_stamp_jump(base_log, tmp_path):
    """On main `replay --stream` waited 31 years in silence for the second record."""
    d = copy_log(base_log, tmp_path)
    t0 = 1_700_000_000_000_000
    write_tlog(d / "mission.tlog", [t0, t0 + 10**15, t0 + 10**15 + 10_000])
    res = gcs("replay", d, "--stream", "--to", "udpout:127.0.0.1:9", "--quiet", timeout=60)
    refused(res, "mission.tlog", "record 2", "stamped")


def test_zenoh_replay_refuses_a_step_time_jump(base_log, tmp_path):
    """The mission log's step times pace `replay --zenoh`: a last step at t = 1e9 s waited 31 years."""
    d = copy_log(base_log, tmp_path)
    lines = (d / "mission.jsonl").read_text().splitlines(keepends=True)
    k = [i for i, line in enumerate(lines) if json.loads(line)["type"] == "step"][-1]
    step = json.loads(lines[k])
    step["t"] = 1e9
    lines[k] = json.dumps(step) + "\n"
    (d / "mission.jsonl").write_text("".join(lines))
    refused(gcs("replay", d, "--zenoh", "--quiet", timeout=60), "mission.jsonl", "step 5", "stamped")


def test_stream_reads_a_huge_sparse_tlog_a_chunk_at_a_time(base_log, tmp_path):
    """A 16 GiB sparse mission.tlog (free to make): on main read whole (MemoryError under a 4 GiB address
    space limit); now read a chunk at a time, and refused at its first record."""
    d = copy_log(base_log, tmp_path)
    with (d / "mission.tlog").open("wb") as fh:
        fh.truncate(16 << 30)
    res = gcs("replay", d, "--stream", "--to", "udpout:127.0.0.1:9", "--quiet", timeout=120, address_space=4 << 30)
    refused(res, "mission.tlog", "record at byte 0", "no MAVLink frame")


# --- 6. smaller ----------------------------------------------------------------------------------------------
def test_keys_init_makes_private_folders_under_umask_000(tmp_path):
    res = gcs("keys", "init", tmp_path / "keys" / "team" / "a", "--agents", "0,1", umask=0o000, timeout=120)
    assert res.returncode == 0, res.stderr
    for folder in (tmp_path / "keys", tmp_path / "keys" / "team", tmp_path / "keys" / "team" / "a"):
        assert folder.stat().st_mode & 0o777 == 0o700, (folder, oct(folder.stat().st_mode))
    for f in (tmp_path / "keys" / "team" / "a").iterdir():
        assert f.stat().st_mode & 0o777 == 0o600, f


@pytest.mark.parametrize("text", ["admit \u0663", "admit \uff13", "admit \u0967"])
def test_admit_takes_only_ascii_digits(text):
    """`admit ٣` (an Arabic-Indic three) was taken as `admit 3`."""
    from gcs.run.operator import parse_command

    cmd = parse_command(text)
    assert cmd is not None and cmd.verb == "invalid" and cmd.agent is None
    assert parse_command("admit 3") == parse_command("admit 3 ")
    assert parse_command("admit 3").agent == 3  # type: ignore[union-attr]
