"""Tests of bench/speed.py and its programs: the FLOP-count program, the measurement's order and
medians with the timed runs faked, the speed tables and the targets."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from bench import speed
from bench.options import SpeedOptions


def test_flop_count_program_records_each_matmul_with_its_shapes(tmp_path):
    """The COUNT_FLOPS program on a script of two matmuls, one of them on a transposed view and a broadcast
    bias: torch's FLOP count (2 m k n each) and each call's op, shapes, strides and count."""
    script = tmp_path / "two_matmuls.py"
    script.write_text(
        "import torch\n"
        "a, b = torch.ones(8, 4), torch.ones(2, 4)\n"
        "for _ in range(3):\n"
        "    a @ b.t()\n"
        "torch.addmm(torch.zeros(2), a, b.t())\n"
    )
    out = tmp_path / "counted.json"
    command = [sys.executable, str(speed.COUNT_FLOPS), str(script), str(out)]
    subprocess.run(command, check=True, cwd=tmp_path)
    counted = json.loads(out.read_text())
    assert counted["flops"] == 4 * 2 * 8 * 4 * 2
    assert sorted(counted["matmuls"]) == [
        ["addmm", [[[2], [1]], [[8, 4], [4, 1]], [[4, 2], [1, 4]]], 1],
        ["mm", [[[8, 4], [4, 1]], [[4, 2], [1, 4]]], 3],
    ]


def fake_speed_run(monkeypatch, tmp_path, fake_timed_run, repeats: int) -> str:
    """results/speed.md of `measure_speed` with the timed runs faked (1 GFLOP and 5 ms of matmuls
    per update, 100 GFLOP/s, random actions at 8,000 steps/s and MiniGrid's own env at 4,000)."""
    monkeypatch.setattr(speed, "timed_run", fake_timed_run)
    matmuls = {"flops": 1e9, "matmul_ms": 5.0}
    monkeypatch.setattr(speed, "update_matmuls", lambda cmd, path, name: matmuls)
    monkeypatch.setattr(speed, "matmul_rate", lambda: 100e9)
    monkeypatch.setattr(
        speed,
        "random_action_sps",
        lambda steps, episode_length=None, stock=False: 4000.0 if stock else 8000.0,
    )
    monkeypatch.setattr(speed, "export_revision", lambda rev, folder: tmp_path / "old")
    cmd = SpeedOptions(
        baseline="abc123",
        cartpole_steps=1000,
        crossing_steps=40,
        root=str(tmp_path / "r"),
        out_dir=str(tmp_path / "o"),
        repeats=repeats,
    )
    return speed.measure_speed(cmd).read_text()


def test_speed_repeats_interleave_the_versions_and_take_medians(tmp_path, monkeypatch):
    """--repeats 3: baseline, current, baseline, current, ... per script; each figure is the
    median of its three runs (a slow spell in one run does not move it)."""
    calls = []
    slow = {1: 1.0, 2: 3.0, 3: 1.1}  # the second repeat runs 3x slower

    def fake_timed_run(cmd, name, command):
        calls.append(name)
        version, stem, repeat = name.split("__")[:3]
        speedup = (1.0 if version == "baseline" else 2.0) / slow[int(repeat)]
        if stem in ("sac_continuous_cartpole", "dbc_sac", "deeps_sac"):
            return {"train_sps": 1e3 / (20.0 / speedup), "metrics": {"num_updates": 1000}}
        return {"train_sps": 1000.0 * speedup}

    text = fake_speed_run(monkeypatch, tmp_path, fake_timed_run, repeats=3)
    sac = [name for name in calls if "sac_continuous" in name]
    assert sac == [
        f"{v}__sac_continuous_cartpole__{r}" for r in (1, 2, 3) for v in ("baseline", "current")
    ]
    # medians: baseline 20 x 1.1 = 22 ms, current 11 ms; steps/s 1000 / 1.1 and 2000 / 1.1
    assert "| `sac_continuous_cartpole.py` | 22.00 | 11.00 | 2.00x | 1.00x |" in text
    assert "| `ppo_crossing.py` | 909 | 1818 | 2.00x |" in text
    # the options that differ from their defaults, so that the command reruns this measurement
    command = (
        "python benchmark.py speed --baseline abc123 --cartpole-steps 1000 --crossing-steps 40"
    )
    assert f"`{command} --repeats 3`" in text
    assert "Each figure is the median of 3 runs, baseline and current interleaved." in text


def test_speed_runs_each_script_beside_its_baseline_and_tabulates_ratios(tmp_path, monkeypatch):
    """measure_speed: each script's baseline copy, then the working tree's, with the same flags;
    the table's ratios recomputed here from the fake measurements."""
    calls = []
    ms = {"sac_continuous_cartpole": 20.0, "dbc_sac": 26.0, "deeps_sac": 28.0}
    sps = {"ppo_crossing": 2000.0, "rapid_ppo": 1800.0, "dbc_ppo_crossing": 1500.0}
    sps["deeps_ppo_crossing"] = 1400.0

    def fake_timed_run(cmd, name, command):
        calls.append((name, command))
        version, stem = name.split("__")[:2]
        speedup = 1.0 if version == "baseline" else 2.0
        if stem in ms:  # 1,000 updates over the run's 1,000 steps
            return {"train_sps": 1e3 / (ms[stem] / speedup), "metrics": {"num_updates": 1000}}
        short = 0.5 if name.endswith("__short") else 1.0
        return {"train_sps": sps[stem] * speedup * short}

    text = fake_speed_run(monkeypatch, tmp_path, fake_timed_run, repeats=1)
    scripts = [s for family in speed.SPEED_SCRIPTS.values() for s in family]
    timed = [(name, command) for name, command in calls if not name.endswith("__short")]
    assert [name for name, _ in timed] == [
        f"{version}__{script[:-3]}" for script in scripts for version in ("baseline", "current")
    ]
    for (_, old), (_, new) in zip(timed[::2], timed[1::2]):
        assert old[1] == str(tmp_path / "old" / Path(new[1]).name)  # the baseline's copy
        assert old[2:] == new[2:]  # the same flags
    deeps = dict(timed)["current__deeps_ppo_crossing"]
    assert deeps[deeps.index("--aggregation-start") + 1] == "20"
    # dbc_sac: 26 -> 13 ms (2.00x), 13 / 10 ms of SAC = 1.30x; 1 GFLOP at 100 GFLOP/s = 10 ms;
    # matmuls alone 5 ms, 0.38 of 13
    row = "| `dbc_sac.py` | 26.00 | 13.00 | 2.00x | 1.30x | 1.00 | 1.00x | 10.00 | 0.77 | 5.00 | 0.38 |"
    assert row in text
    # rapid: 1800 -> 3600 steps/s; 3600 / 8000 = 0.45 of the env, 3600 / 4000 = 0.90 of the
    # stock env; PPO 4000 / 3600 = 1.11x; short episodes: half of each
    row = "| `rapid_ppo.py` | 1800 | 3600 | 2.00x | 0.45 | 0.90 | 1.11x | 1800 | 0.23 | 1.11x |"
    assert row in text
    assert "--baseline abc123" in text


def test_speed_table_without_a_baseline_has_no_baseline_columns(tmp_path):
    """Without --baseline: one measurement column per family, ratios to the family's base."""
    results = {
        (script, ""): {
            "ms_per_update": 10.0 * (i + 1),
            "flops": 5e8 * (1 + i / 4),
            "matmul_ms": 4.0 * (i + 1) ** 2,
        }
        for i, script in enumerate(speed.SPEED_SCRIPTS["cartpole"])
    }
    results |= {
        (script, ""): {"train_sps": 4000.0 / (i + 1), "short_sps": 2000.0 / (i + 1)}
        for i, script in enumerate(speed.SPEED_SCRIPTS["crossing"])
    }
    cmd = SpeedOptions(root=str(tmp_path))
    text = speed.format_speed(cmd, results, 100e9, (8000.0, 4000.0, 2500.0))
    assert "baseline" not in text and "speed-up" not in text
    # dbc_sac: 20 ms, 2.00x SAC's 10 ms; 0.625 GFLOP (1.25x SAC's 0.5) at 100 GFLOP/s = 6.25 ms,
    # 0.31 of 20; matmuls alone 16 ms, 0.80 of 20
    assert "| `dbc_sac.py` | 20.00 | 2.00x | 0.62 | 1.25x | 6.25 | 0.31 | 16.00 | 0.80 |" in text
    # rapid: 2000 steps/s = 0.25 of 8000 and 0.80 of the stock env's 2500, 2.00x PPO's time per
    # step; short: 1000 of 4000
    assert "| `rapid_ppo.py` | 2000 | 0.25 | 0.80 | 2.00x | 1000 | 0.25 | 2.00x |" in text
    assert "MiniGrid's own crossing env" in text and "2500 steps/s" in text


def test_speed_targets_are_checked_on_the_measurements(tmp_path):
    """The Targets section: each target's measured value, recomputed here, and whether it is met;
    a value exactly at a target's bound meets it."""
    ms = {"sac_continuous_cartpole.py": (15.0, 10.0), "dbc_sac.py": (30.0, 13.0)}
    ms["deeps_sac.py"] = (30.0, 14.0)
    results = {}
    for script, (old, new) in ms.items():
        results[script, "baseline"] = {"ms_per_update": old, "flops": 1e9, "matmul_ms": 1.0}
        results[script, ""] = {"ms_per_update": new, "flops": 1e9, "matmul_ms": 1.0}
    sps = {"ppo_crossing.py": (3000.0, 2000.0), "rapid_ppo.py": (2000.0, 1000.0)}
    sps |= {"dbc_ppo_crossing.py": (2400.0, 1600.0), "deeps_ppo_crossing.py": (1000.0, 1500.0)}
    for script, (train, short) in sps.items():
        for version in ("baseline", ""):
            results[script, version] = {"train_sps": train, "short_sps": short}
    cmd = SpeedOptions(root=str(tmp_path), baseline="abc123")
    text = speed.format_speed(cmd, results, 100e9, (8000.0, 4000.0, 2500.0))
    targets = text.split("## Targets", 1)[1].splitlines()
    rows = {line for line in targets if line.startswith("| ") and not line.startswith("| target")}
    # SAC 15 -> 10 ms: 1.50x, at the bound
    assert (
        "| speed-up per update over the baseline >= 1.5x | `sac_continuous_cartpole.py` | 1.50x | yes |"
        in rows
    )
    # DBC 13 / 10 = 1.30x (met), DeePS 14 / 10 = 1.40x (not met)
    assert "| time per update <= 1.3x SAC's | `dbc_sac.py` | 1.30x | yes |" in rows
    assert "| time per update <= 1.3x SAC's | `deeps_sac.py` | 1.40x | no |" in rows
    # PPO 3000 / 2500 = 1.20 of MiniGrid's own env, 3000 / 8000 = 0.38 of the scripts' env
    assert (
        "| steps/s >= 0.5 of MiniGrid's own env's random-action rate | `ppo_crossing.py` | 1.20 | yes |"
        in rows
    )
    assert (
        "| steps/s >= 0.5 of the scripts' env's random-action rate | `ppo_crossing.py` | 0.38 | no |"
        in rows
    )
    # RAPID 3000 / 2000 = 1.50x, 2000 / 1000 = 2.00x: not met (short episodes);
    # DBC-PPO 1.25x / 1.25x: met; DeePS-PPO 3.00x / 1.33x: not met (random policy)
    assert (
        "| time per step <= 1.5x PPO's, random / short episodes | `rapid_ppo.py` | 1.50x / 2.00x | no |"
        in rows
    )
    assert (
        "| time per step <= 1.5x PPO's, random / short episodes | `dbc_ppo_crossing.py` | 1.25x / 1.25x | yes |"
        in rows
    )
    assert (
        "| time per step <= 1.5x PPO's, random / short episodes | `deeps_ppo_crossing.py` | 3.00x / 1.33x | no |"
        in rows
    )
    assert len(rows) == 1 + 2 + 8 + 3
    # without a baseline there is no speed-up to check
    no_baseline = speed.format_speed(
        SpeedOptions(root=str(tmp_path)), results, 100e9, (8000.0, 4000.0, 2500.0)
    )
    assert (
        "over the baseline" not in no_baseline
        and "| time per update <= 1.3x SAC's |" in no_baseline
    )
