"""Bad mission files never crash: each gives a MissionError naming the key (exit 2 from the CLI, no
traceback), and a file just inside every physical bound still loads.

Every case is missions/paper.toml with one thing broken, written to a file, so that the TOML reader is
part of the test (nan, inf, huge integers, bytes that are not UTF-8).
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from gcs import mission as mission_module
from gcs.mission import BOUNDS, MAX_AGENTS, MAX_FILE_BYTES, MAX_STEPS, MissionError, load_mission

ROOT = Path(__file__).resolve().parents[1]
PAPER_TEXT = (ROOT / "missions" / "paper.toml").read_text()


def sub(*pairs: str, text: str = PAPER_TEXT) -> str:
    """paper.toml with each `old` (which must occur exactly once) replaced by `new`; pairs: old, new, ..."""
    for old, new in zip(pairs[::2], pairs[1::2], strict=True):
        assert text.count(old) == 1, f"{old!r} occurs {text.count(old)} times in paper.toml"
        text = text.replace(old, new)
    return text


def drop_section(name: str, text: str = PAPER_TEXT) -> str:
    """The text without the table `[name]` (up to the next table header)."""
    out, skip = [], False
    for line in text.splitlines(keepends=True):
        if line.startswith("["):
            skip = line.strip() == f"[{name}]"
        if not skip:
            out.append(line)
    return "".join(out)


def without_agents(text: str = PAPER_TEXT) -> str:
    return text[: text.index("[[agents]]")]


def one_agent(text: str = PAPER_TEXT) -> str:
    first = text.index("[[agents]]")
    return text[: text.index("[[agents]]", first + 1)]


def agents(n: int, side: float = 5.0) -> str:
    """n agents on a square lattice inside [-side, side]^2 at z = 3, focal length 4, ids 0..n-1."""
    k = math.ceil(math.sqrt(n))
    step = 2 * side / max(k - 1, 1)
    return "".join(f"[[agents]]\nid = {i}\nposition = [{-side + step * (i % k):.4f}, {-side + step * (i // k):.4f}, "
                   f"3.0]\nfocal_length = 4.0\n" for i in range(n))


def polygon(vertices: int, radius: float = 6.0) -> str:
    pts = [[radius * math.cos(2 * math.pi * k / vertices), radius * math.sin(2 * math.pi * k / vertices)]
           for k in range(vertices)]
    return "polygon = [" + ", ".join(f"[{x!r}, {y!r}]" for x, y in pts) + "]"


def gaussians(n: int) -> str:
    return "".join(f"[[density.gaussian]]\nweight = 100.0\nmean = [{-5 + 10 * k / max(n - 1, 1):.3f}, 0.0]\n"
                   "cov = [[4.0, 0.0], [0.0, 4.0]]\n" for k in range(n))


def density_with(extra: str) -> str:
    """paper.toml whose [density] has only its base and then `extra`."""
    start = PAPER_TEXT.index("[density]")
    end = PAPER_TEXT.index("[sensing]")
    return PAPER_TEXT[:start] + "[density]\nbase = 10.0\n" + extra + "\n" + PAPER_TEXT[end:]


POLY_LINE = "polygon = [[-6.0, -6.0], [6.0, -6.0], [6.0, 6.0], [-6.0, 6.0]]"
GAIN = "\ngain = 2e-4"
R_LINE = "\nr = 4.0"

# (case id, file content (str, bytes, or a callable making the path), words the message must contain).
# The first eight are the ones measured on main (issue 8): tracebacks, a hang, and values accepted and flown.
Content = str | bytes | Callable[[Path], Path]


def _directory(tmp: Path) -> Path:
    d = tmp / "mission_dir.toml"
    d.mkdir()
    return d


BAD: list[tuple[str, Content, list[str]]] = [
    # -- the eight of the issue
    ("non-utf8", b"\xff\xfe" + PAPER_TEXT.encode(), ["bad.toml", "not UTF-8", "0xff"]),
    ("directory", _directory, ["mission_dir.toml", "is a directory"]),
    ("resolution-1e-9", sub("resolution = 0.05", "resolution = 1e-9"),
     ["domain.resolution", "1e-09", "cells", "memory budget", "or coarser fits"]),
    ("id-1e20", sub("id = 0\n", "id = 100000000000000000000\n"), ["agents[0].id", "100000000000000000000", "65535"]),
    ("gain-1e308", sub(GAIN, "\ngain = 1e308"), ["controller.gain", "1e+308", "at most 1000"]),
    ("dt-1e-300", sub("dt = 0.05", "dt = 1e-300"), ["mission.dt", "1e-300", "at least 0.001"]),
    ("speed-1e308", sub("speed = 1.0", "speed = 1e308"), ["limits.speed", "1e+308", "at most 30"]),
    ("duration-1e308", sub("duration = 60.0", "duration = 1e308"), ["mission.duration", "1e+308", "86400"]),
    # -- files that are not a mission's TOML
    ("empty-file", "", ["mission.name", "missing"]),
    ("binary-not-utf8", bytes(range(256)) * 8, ["bad.toml", "not UTF-8"]),
    ("binary-utf8-with-nul", b"\x00\x01\x02PNG\x00" * 50, ["bad.toml", "not valid TOML"]),
    ("not-toml", "this is a mission, honest\n", ["bad.toml", "not valid TOML"]),
    ("nested-too-deeply", "x = " + "[" * 5000 + "]" * 5000 + "\n" + PAPER_TEXT, ["bad.toml", "TOML"]),
    ("too-large", PAPER_TEXT + "#" * MAX_FILE_BYTES + "\n", ["bad.toml", "bytes"]),
    # -- wrong types, missing and unknown parts
    ("section-not-a-table", 'mission = "paper"\n' + drop_section("mission"), ["mission", "expected a table"]),
    ("section-array-of-tables", sub("[limits]", "[[limits]]"), ["limits", "expected a table"]),
    ("agents-not-tables", "agents = [1, 2]\n" + without_agents(), ["agents[0]", "expected a table"]),
    ("agents-a-number", "agents = 5\n" + without_agents(), ["agents", "[[agents]]"]),
    ("no-agents", without_agents(), ["agents", "[[agents]]"]),
    ("missing-section", drop_section("sensing"), ["sensing.r", "missing"]),
    ("unknown-key", sub("z_max = 8.0", "z_max = 8.0\nceiling = 9.0"), ["limits.ceiling", "unknown key"]),
    ("unknown-section", PAPER_TEXT.replace("[mission]", "[camera]\nr = 1\n\n[mission]"), ["camera", "unknown section"]),
    ("gaussians-a-number", density_with("gaussian = 5"), ["density.gaussian", "array of tables"]),
    ("string-for-number", sub("dt = 0.05", 'dt = "fast"'), ["mission.dt", "'fast'", "finite number"]),
    ("bool-for-number", sub("speed = 1.0", "speed = true"), ["limits.speed", "True"]),
    ("float-id", sub("id = 0\n", "id = 1e20\n"), ["agents[0].id", "integer"]),
    ("negative-id", sub("id = 0\n", "id = -1\n"), ["agents[0].id", "-1"]),
    ("id-65536", sub("id = 0\n", "id = 65536\n"), ["agents[0].id", "65536", "at most 65535"]),
    ("name-not-a-key-chunk", sub('name = "paper"', 'name = "a/b"'), ["mission.name", "'a/b'", "key chunk"]),
    ("name-too-long", sub('name = "paper"', f'name = "{"p" * 65}"'), ["mission.name", "64 characters"]),
    ("mavlink-too-long", sub("id = 0\n", f'id = 0\nmavlink = "{"u" * 300}"\n'), ["agents[0].mavlink", "256"]),
    # -- NaN, infinities, huge integers, negative zero
    ("nan", sub("M = 0.2", "M = nan"), ["cbf.M", "nan", "finite"]),
    ("inf", sub("speed = 1.0", "speed = inf"), ["limits.speed", "inf", "finite"]),
    ("minus-inf", sub("z_min = 1.5", "z_min = -inf"), ["limits.z_min", "-inf", "finite"]),
    ("nan-in-position", sub("position = [-1.8, -1.6, 3.0]", "position = [nan, -1.6, 3.0]"),
     ["agents[0].position", "finite"]),
    ("huge-integer-dt", sub("dt = 0.05", "dt = 1" + "0" * 400), ["mission.dt", "finite number"]),
    ("huge-integer-in-polygon", sub(POLY_LINE, "polygon = [[-6, -6], [1" + "0" * 400 + ", -6], [6, 6], [-6, 6]]"),
     ["domain.polygon[1]", "finite"]),
    ("negative-zero-resolution", sub("resolution = 0.05", "resolution = -0.0"), ["domain.resolution", "positive"]),
    ("negative-zero-dt", sub("dt = 0.05", "dt = -0.0"), ["mission.dt", "positive"]),
    # -- every bound
    ("dt-above-10s", sub("dt = 0.05", "dt = 11.0", "duration = 60.0", "duration = 600.0"),
     ["mission.dt", "at most 10"]),
    ("duration-above-24h", sub("duration = 60.0", "duration = 86401.0"), ["mission.duration", "at most 86400"]),
    ("too-many-steps", sub("dt = 0.05", "dt = 0.001", "duration = 60.0", "duration = 20000.0"),
     ["mission.duration", "steps", str(MAX_STEPS)]),
    ("history-over-budget", sub("dt = 0.05", "dt = 0.01", "duration = 60.0", "duration = 50000.0"),
     ["mission.duration", "per-step history", "memory budget", "or less fits"]),
    ("climb", sub("climb = 0.5", "climb = 10.5"), ["limits.climb", "at most 10"]),
    ("zoom-rate", sub("zoom_rate = 2.0", "zoom_rate = 1e4"), ["limits.zoom_rate", "at most 1000"]),
    ("z-max", sub("z_max = 8.0", "z_max = 2e4"), ["limits.z_max", "at most 10000"]),
    ("focal-max-absolute", sub("focal_max = 12.0", "focal_max = 2e4"), ["limits.focal_max", "at most 10000"]),
    ("focal-max-vs-r", sub(R_LINE, "\nr = 0.01"), ["limits.focal_max", "sensing.r"]),
    ("focal-min-vs-r", sub("focal_min = 2.8", "focal_min = 0.001"), ["limits.focal_min", "sensing.r"]),
    ("min-separation", sub("z_max = 8.0", "z_max = 8.0\nmin_separation = 2e4"),
     ["limits.min_separation", "at most 10000"]),
    ("focal-length-absolute", sub("focal_length = 4.0\n[[agents]]\nid = 1", "focal_length = 1e5\n[[agents]]\nid = 1"),
     ["agents[0].focal_length", "at most 10000"]),
    ("sensing-r", sub(R_LINE, "\nr = 1e4"), ["sensing.r", "at most 1000"]),
    ("kappa", sub("kappa = 4.0", "kappa = 1000.0"), ["sensing.kappa", "at most 100"]),
    ("preferred-range", sub("R = 3.0", "R = 1e6"), ["sensing.R", "at most 10000"]),
    ("sigma-tiny", sub("\nsigma = 0.3", "\nsigma = 1e-200"), ["sensing.sigma", "at least 0.001"]),
    ("cbf-M", sub("M = 0.2", "M = 1e308"), ["cbf.M", "at most 10000"]),
    ("w-lambda-tiny", sub("\nw_lambda = 1e5", "\nw_lambda = 1e-300"), ["cbf.w_lambda", "at least 1e-06"]),
    ("w-lambda-huge", sub("\nw_lambda = 1e5", "\nw_lambda = 1e300"), ["cbf.w_lambda", "at most 1e+09"]),
    ("alpha-gain", sub("alpha_gain = 1.0", "alpha_gain = 1e308"), ["cbf.alpha_gain", "at most 1e+06"]),
    ("limits-gain-inf", sub("limits_gain = 1.0", "limits_gain = inf"), ["cbf.limits_gain", "finite"]),
    ("limits-gain", sub("limits_gain = 1.0", "limits_gain = 1e4"), ["cbf.limits_gain", "at most 1000"]),
    ("zoom-gain", sub("zoom_gain = 2e-4", "zoom_gain = 1e5"), ["controller.zoom_gain", "at most 1000"]),
    ("density-base", sub("base = 10.0", "base = 1e300"), ["density.base", "at most 1e+06"]),
    ("gaussian-weight", sub("weight = 3000.0", "weight = 1e308"), ["density.gaussian[0].weight", "1e6"]),
    ("gaussian-mean", sub("mean = [0.6, 2.8]", "mean = [1e300, 2.8]"), ["density.gaussian[0].mean", "100000 m"]),
    ("gaussian-cov-tiny", sub("cov = [[20.0, 6.0], [6.0, 20.0]]", "cov = [[1e-200, 0.0], [0.0, 1e-200]]"),
     ["density.gaussian[0].cov", "1e-6"]),
    ("gaussian-cov-huge", sub("cov = [[20.0, 6.0], [6.0, 20.0]]", "cov = [[1e300, 0.0], [0.0, 1e300]]"),
     ["density.gaussian[0].cov", "1e12"]),
    ("too-many-gaussians", density_with(gaussians(101)), ["density.gaussian", "at most 100"]),
    ("polygon-coordinate", sub(POLY_LINE, "polygon = [[-6.0, -6.0], [2e5, -6.0], [6.0, 6.0], [-6.0, 6.0]]"),
     ["domain.polygon[1]", "100000 m"]),
    ("polygon-not-convex", sub(POLY_LINE, "polygon = [[-6.0, -6.0], [6.0, -6.0], [0.0, 0.0], [6.0, 6.0], [-6.0, 6.0]]"),
     ["domain.polygon", "not convex"]),
    ("polygon-too-many-vertices", sub(POLY_LINE, polygon(101)), ["domain.polygon", "101 vertices", "at most 100"]),
    ("polygon-a-string", sub(POLY_LINE, 'polygon = "square"'), ["domain.polygon", "vertices"]),
    # -- agents
    ("duplicate-ids", sub("id = 1\n", "id = 0\n"), ["agents.id", "more than once"]),
    ("agent-outside-domain", sub("position = [-1.8, -1.6, 3.0]", "position = [-7.8, -1.6, 3.0]"),
     ["agents[0].position", "outside domain.polygon"]),
    ("agent-below-z-min", sub("position = [-1.8, -1.6, 3.0]", "position = [-1.8, -1.6, 1.0]"),
     ["agents[0].position", "z_min"]),
    ("too-many-agents", without_agents() + agents(MAX_AGENTS + 1), ["agents", f"at most {MAX_AGENTS}"]),
]


def write_case(tmp_path: Path, content: Content) -> Path:
    if callable(content):
        return content(tmp_path)
    path = tmp_path / "bad.toml"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return path


def test_the_table_is_large_enough():
    assert len(BAD) >= 30
    assert len({case for case, _, _ in BAD}) == len(BAD)


@pytest.mark.parametrize(("case", "content", "words"), BAD, ids=[b[0] for b in BAD])
def test_bad_file_is_a_mission_error_naming_the_key(tmp_path, case, content, words):
    path = write_case(tmp_path, content)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    msg = str(info.value)
    for w in words:
        assert w in msg, f"{case}: {w!r} not in {msg!r}"
    assert len(msg) < 1000, f"{case}: message of {len(msg)} characters"


def test_unreadable_file_is_a_mission_error(tmp_path, monkeypatch):
    path = tmp_path / "secret.toml"
    path.write_text(PAPER_TEXT)
    path.chmod(0)
    try:
        try:
            path.open("rb").close()
        except PermissionError:
            pass
        else:  # root reads anything: make the read fail as it would for anyone else
            def refuse(self, *args, **kwargs):
                raise PermissionError(13, "Permission denied", str(self))
            monkeypatch.setattr(Path, "open", refuse)
        with pytest.raises(MissionError, match=r"secret\.toml: cannot read the mission file: Permission denied"):
            load_mission(path)
    finally:
        path.chmod(0o600)


def test_not_a_regular_file_is_a_mission_error():
    with pytest.raises(MissionError, match=r"/dev/null: not a regular file"):
        load_mission("/dev/null")
    with pytest.raises(MissionError, match="cannot read"):
        load_mission("nul\0byte.toml")
    with pytest.raises(MissionError, match="expected a file path or a dict"):
        load_mission(42)  # type: ignore[arg-type]


def test_every_number_in_the_mission_file_has_a_bound():
    """A new numeric key needs a physical bound (BOUNDS) too, or bad input reaches the controllers."""
    numeric = [f"{section}.{key}" for section, spec in mission_module._SECTIONS.items()
               for key, (kind, _) in spec.items() if kind in ("pos", "nonneg", "num", "int")]
    numeric += [f"agents.{key}" for key, (kind, _) in mission_module._AGENT_KEYS.items()
                if kind in ("pos", "nonneg", "num", "int")]
    assert [k for k in numeric if k not in BOUNDS] == []


# -- just inside every bound: these load.

EDGE: list[tuple[str, str]] = [
    ("dt-1ms", sub("dt = 0.05", "dt = 0.001")),
    ("dt-10s", sub("dt = 0.05", "dt = 10.0")),
    ("duration-24h", sub("duration = 60.0", "duration = 86400.0")),
    ("max-steps-one-agent", sub("dt = 0.05", "dt = 0.001", "duration = 60.0", f"duration = {(MAX_STEPS - 1) / 1000}",
                                text=one_agent())),
    ("speed-climb-zoom", sub("speed = 1.0", "speed = 30.0", "climb = 0.5", "climb = 10.0", "zoom_rate = 2.0",
                             "zoom_rate = 1000.0")),
    ("altitudes", sub("z_min = 1.5", "z_min = 1e-3", "z_max = 8.0", "z_max = 1e4")),
    ("focal-ratio-edges", sub("focal_min = 2.8", "focal_min = 0.004", "focal_max = 12.0", "focal_max = 4000.0")),
    ("focal-absolute", sub(R_LINE, "\nr = 1000.0", "focal_max = 12.0", "focal_max = 1e4",
                           "focal_length = 4.0\n[[agents]]\nid = 1", "focal_length = 1e4\n[[agents]]\nid = 1",
                           "position = [-1.8, -1.6, 3.0]",
                           "position = [-1.8, -1.6, 8.0]")),
    ("sensing-edges", sub("kappa = 4.0", "kappa = 100.0", "R = 3.0", "R = 1e4", "\nsigma = 0.3", "\nsigma = 1e-3")),
    ("sigma-large", sub("\nsigma = 0.3", "\nsigma = 1e4")),
    ("cbf-edges", sub("enabled = true", "enabled = false", "M = 0.2", "M = 1e4", "\nw_lambda = 1e5", "\nw_lambda = 1e9",
                      "alpha_gain = 1.0", "alpha_gain = 1e6", "limits_gain = 1.0", "limits_gain = 1000.0")),
    ("w-lambda-small", sub("\nw_lambda = 1e5", "\nw_lambda = 1e-6")),
    ("gains", sub(GAIN, "\ngain = 1000.0", "zoom_gain = 2e-4", "zoom_gain = 1000.0")),
    ("min-separation", sub("z_max = 8.0", "z_max = 8.0\nmin_separation = 1e4", text=one_agent())),
    ("density-edges", sub("base = 10.0", "base = 1e6", "weight = 3000.0", "weight = 1e6", "weight = 2500.0",
                          "weight = -1e6", "mean = [0.6, 2.8]", "mean = [1e5, -1e5]",
                          "cov = [[20.0, 6.0], [6.0, 20.0]]", "cov = [[1e-6, 0.0], [0.0, 1e-6]]",
                          "cov = [[12.0, -2.4], [-2.4, 12.0]]",
                          "cov = [[1e12, 0.0], [0.0, 1e12]]")),
    ("hundred-gaussians", density_with(gaussians(100))),
    ("polygon-100-vertices", sub(POLY_LINE, polygon(100))),
    ("polygon-at-1e5", sub(POLY_LINE, "polygon = [[-1e5, -1e5], [1e5, -1e5], [1e5, 1e5], [-1e5, 1e5]]",
                           "resolution = 0.05", "resolution = 100.0")),
    ("ids-0-and-65535", sub("id = 1\n", "id = 65535\n")),
    # 254 agents fit the paper's square only 0.67 m apart: under the vehicles' default separation (1 m),
    # which a mission of so many small vehicles lowers.
    ("254-agents", without_agents() + agents(MAX_AGENTS) + "[vehicles]\nseparation = 0.5\n"),
    ("name-64", sub('name = "paper"', f'name = "{"p" * 64}"')),
    ("mavlink-256", sub("id = 0\n", f'id = 0\nmavlink = "udpin:{"h" * 244}:14540"\n')),
    ("negative-zero-min-separation", sub("z_max = 8.0", "z_max = 8.0\nmin_separation = -0.0")),
    ("file-of-max-size", PAPER_TEXT + "#" * (MAX_FILE_BYTES - len(PAPER_TEXT.encode()) - 1) + "\n"),
]


@pytest.mark.parametrize(("case", "text"), EDGE, ids=[e[0] for e in EDGE])
def test_file_just_inside_the_bounds_loads(tmp_path, case, text):
    path = tmp_path / "edge.toml"
    path.write_text(text)
    m = load_mission(path)
    assert m.n >= 1
    if case == "negative-zero-min-separation":
        assert math.copysign(1.0, m.limits.min_separation) == 1.0
    if case == "254-agents":
        assert m.n == MAX_AGENTS


def test_the_resolution_the_error_suggests_fits(tmp_path):
    path = tmp_path / "fine.toml"
    path.write_text(sub("resolution = 0.05", "resolution = 1e-4"))
    with pytest.raises(MissionError) as info:
        load_mission(path)
    fit = float(re.search(r"a resolution of ([0-9.e+-]+) m or coarser fits", str(info.value)).group(1))
    assert 1e-4 < fit < 0.05
    path.write_text(sub("resolution = 0.05", f"resolution = {fit!r}"))
    assert load_mission(path).resolution == fit


def test_the_duration_the_error_suggests_fits(tmp_path):
    path = tmp_path / "long.toml"
    path.write_text(sub("dt = 0.05", "dt = 0.01", "duration = 60.0", "duration = 50000.0"))
    with pytest.raises(MissionError) as info:
        load_mission(path)
    fit = float(re.search(r"a duration of ([0-9.e+-]+) s or less fits", str(info.value)).group(1))
    path.write_text(sub("dt = 0.05", "dt = 0.01", "duration = 60.0", f"duration = {fit!r}"))
    assert load_mission(path).duration == fit


def test_overrides_go_through_the_same_bounds():
    m = load_mission(ROOT / "missions" / "paper.toml")
    for section, key, value in (("mission", "duration", 1e308), ("mission", "dt", 1e-300),
                                ("limits", "speed", 1e308), ("domain", "resolution", 1e-9)):
        with pytest.raises(MissionError, match=f"{section}.{key}"):
            m.with_section(section, **{key: value})


# -- the real CLI, for a handful (each is a process start): exit 2, the key named, no traceback.

CLI = [
    ("simulate", "non-utf8", []),
    ("simulate", "directory", []),
    ("simulate", "resolution-1e-9", []),
    ("simulate", "dt-1e-300", []),
    ("simulate", "id-1e20", []),
    ("run", "speed-1e308", []),
    ("run", "gain-1e308", ["--sim"]),
]
_BY_ID = {case: (content, words) for case, content, words in BAD}


@pytest.mark.parametrize(("command", "case", "extra"), CLI, ids=[f"{c}-{k}" for c, k, _ in CLI])
def test_cli_exits_2_naming_the_key(tmp_path, command, case, extra):
    content, words = _BY_ID[case]
    path = write_case(tmp_path, content)
    log = tmp_path / "log"
    proc = subprocess.run([sys.executable, "-m", "gcs.cli", command, str(path), "--log", str(log), "--quiet", *extra],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2, out
    assert "Traceback" not in out
    assert words[0] in " ".join(out.split()), out  # rich may wrap the line
    assert not log.exists()


def test_cli_simulate_duration_override_is_bounded(tmp_path):
    paper = ROOT / "missions" / "paper.toml"
    for value, key in (("1e308", "mission.duration"), ("-1", "--duration"), ("nan", "--duration")):
        proc = subprocess.run([sys.executable, "-m", "gcs.cli", "simulate", str(paper), f"--duration={value}",
                               "--quiet"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
        out = proc.stdout + proc.stderr
        assert proc.returncode == 2 and "Traceback" not in out and key in out, out
