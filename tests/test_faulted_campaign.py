"""tools/faulted_campaign.py on a few flights of seed 1 by the real `gcs run --sim`, and its judge failing
flights whose files were doctored (so the judge itself can fail).

The flights (each a random mission of tools/campaign.py with its faults drawn from (seed, index)):
1 mixed (loss, latency with jitter, noise, wind with gusts on every vehicle), 4 battery (one vehicle at
12 % draining into PX4's low-battery failsafe), 9 gusts with a Ctrl-C typed in a pseudo-terminal during
take-off, 10 a removed vehicle."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest

from tests.simtools.gcsrun import ROOT

sys.path.insert(0, str(ROOT / "tools"))
import faulted_campaign as fc

FLIGHTS = [1, 4, 9, 10]


def test_the_chosen_flights_cover_every_family_of_fault_and_a_sigint():
    plans = {i: fc.draw_faults(1, i, fc.draw_mission(1, i, fc.DURATION)[0].n, fc.DURATION) for i in FLIGHTS}
    families = {p["family"] for p in plans.values()}
    assert {"mixed", "battery", "gust", "remove"} <= families, plans
    assert any(p["signal"] and p["signal"]["signal"] == "SIGINT" for p in plans.values()), plans


def test_a_mission_is_the_same_whatever_the_campaign_size():
    a, _ = fc.draw_mission(1, 7, fc.DURATION)
    b, _ = fc.draw_mission(1, 7, fc.DURATION)
    assert a.to_dict() == b.to_dict() and a.n <= fc.MAX_AGENTS
    assert fc.draw_faults(1, 7, a.n, fc.DURATION) == fc.draw_faults(1, 7, b.n, fc.DURATION)


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    keep = tmp_path_factory.mktemp("faulted")
    records = fc.run_campaign(FLIGHTS, seed=1, jobs=2, keep=str(keep))
    return keep, {r["index"]: r for r in records}


@pytest.mark.timeout(900)
def test_faulted_flights_pass_every_judgement(flown):
    _, records = flown
    for i, r in records.items():
        assert "error" not in r, r.get("error")
        assert r["ok"], (i, r["failures"], r["command"])
    sigint = records[9]
    assert sigint["sent"]["signal"] == "SIGINT" and sigint["honoured"] and sigint["rc"] == 130, sigint
    summary = fc.summarize(list(records.values()))
    assert summary["ok"] and summary["rows"]["all"]["flights"] == len(FLIGHTS)


def _doctored(keep: Path, index: int, tmp_path: Path, edit) -> Path:
    """A copy of flight `index`'s log folder with its mission log's records passed through edit()."""
    src = keep / f"flight-{index:04d}" / "log"
    dst = tmp_path / f"doctored-{index}"
    shutil.copytree(src, dst)
    lines = [json.loads(ln) for ln in (dst / "mission.jsonl").read_text().splitlines()]
    (dst / "mission.jsonl").write_text("".join(json.dumps(r) + "\n" for r in edit(lines)))
    return dst


@pytest.mark.timeout(900)
def test_the_judge_fails_a_doctored_flight(flown, tmp_path):
    keep, records = flown
    r = records[9]  # interrupted during take-off, every armed vehicle landed: 130
    log = keep / "flight-0009" / "log"
    output = (keep / "flight-0009" / "output.txt").read_text()
    assert fc.judge(log, r["rc"], output, r["sent"], r["plan"])["ok"]
    # The exit status a lying run would give: 0 for an interrupted run.
    lied = fc.judge(log, 0, output, r["sent"], r["plan"])
    assert not lied["ok"] and any("exit 0, expected 130" in f for f in lied["failures"]), lied["failures"]
    # The `interrupted` event removed: the signal was not honoured (and 130 is no longer truthful).
    gone = _doctored(keep, 9, tmp_path, lambda recs: [x for x in recs if x.get("kind") != "interrupted"])
    v = fc.judge(gone, r["rc"], output, r["sent"], r["plan"])
    assert not v["ok"] and any("0 interrupted events" in f for f in v["failures"]), v["failures"]
    assert any("exit 130, expected 1" in f for f in v["failures"]), v["failures"]

    # The outcome says an agent without a fault was lost, and the removed one landed.
    r10 = records[10]
    removed = r10["plan"]["faulty"][0] - 1  # agent id = sysid - 1 in these missions

    def swap(recs):
        for x in recs:
            if x.get("kind") == "outcome":
                other = next(a for a in x["landed"] if a != removed)
                x["landed"] = [a for a in x["landed"] if a != other] + [removed]
                x["lost"] = [other]
                x["why"][str(other)] = "link lost"
        return recs

    lost = _doctored(keep, 10, tmp_path, swap)
    out10 = (keep / "flight-0010" / "output.txt").read_text()
    v = fc.judge(lost, r10["rc"], out10, r10["sent"], r10["plan"])
    assert not v["ok"], v
    assert any("without a fault that explains it" in f for f in v["failures"]), v["failures"]
    assert any("'landed' but not on the ground" in f for f in v["failures"]), v["failures"]
