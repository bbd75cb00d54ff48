"""Time-budgeted schedules (tlnet.budget): the stage split, the plan's arithmetic, the
probe, and the plans of `tlnet train --minutes` and `tlnet demo` (recorded, replayed)."""

import json

import pytest

from tlnet import budget
from tlnet.cli import main
from tlnet.errors import TLNetError

DEMO = (100, 200, 500, 100)  # the demo preset's stage proportions


def test_a_total_splits_in_the_presets_proportions_by_hand():
    assert budget.split_schedule(900, DEMO) == DEMO
    # 10 x (1/9, 2/9, 5/9, 1/9) = 1.11, 2.22, 5.56, 1.11: 1, 2, 5, 1 and the one left to the
    # largest remainder (stage 3's 0.56)
    assert budget.split_schedule(10, DEMO) == (1, 2, 6, 1)
    # 16: 1.78, 3.56, 8.89, 1.78 -> 1, 3, 8, 1 and three more by remainder: stages 3, 1, 4
    assert budget.split_schedule(16, DEMO) == (2, 3, 9, 2)
    assert sum(budget.split_schedule(2101, DEMO)) == 2101
    with pytest.raises(TLNetError):
        budget.split_schedule(0, DEMO)


def test_the_plans_arithmetic_by_hand():
    # stages costing 1, 2, 3, 3 s in the demo's proportions: (100 + 400 + 1500 + 300) / 900
    assert budget.seconds_per_iteration((1, 2, 3, 3), DEMO) == pytest.approx(2300 / 900)
    # 100 s for two models of 0.5 and 1.5 s an iteration: 50 iterations each
    assert budget.plan_total(100, [0.5, 1.5]) == 50
    assert budget.plan_total(1, [0.5, 1.5]) == budget.MIN_ITERATIONS  # never fewer
    assert budget.plan_line("stereo", (210, 420, 1050, 210), (0.1, 0.1, 0.1, 0.1), DEMO) == \
        "stereo: 1,890 iterations (210,420,1050,210) at 10.0 it/s"


def test_a_malformed_plan_is_one_line_naming_it(tmp_path):
    assert budget.read_plan(tmp_path / "plan.json") is None
    (tmp_path / "plan.json").write_text('{"stage_iters": {"mono": "x"}}')
    with pytest.raises(TLNetError, match="unreadable schedule plan") as err:
        budget.read_plan(tmp_path / "plan.json")
    assert str(tmp_path / "plan.json") in str(err.value)


def test_the_probe_times_every_stage(scene):
    from tlnet.config import make_config

    seconds = budget.probe_seconds(make_config("tiny", mode="stereo"), scene, "train", steps=2)
    assert len(seconds) == 4 and all(s > 0 for s in seconds) and seconds[3] == seconds[2]


def test_train_minutes_plans_records_and_an_explicit_schedule_wins(scene, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--data", str(scene), "--preset", "tiny", "--out", str(out), "--minutes", "0.01",
                 "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "plan for 0.01 minutes: stereo: 40 iterations (10,10,10,10)" in printed  # the least a plan trains
    plan = json.loads((out / "plan.json").read_text())
    config = json.loads((out / "config.json").read_text())
    assert plan["stage_iters"]["stereo"] == config["train"]["stage_iters"] == [10, 10, 10, 10]
    assert "trained 40 iterations" in printed
    # an explicit schedule wins over the plan
    out2 = tmp_path / "run2"
    assert main(["train", "--data", str(scene), "--preset", "tiny", "--out", str(out2), "--minutes", "5",
                 "--set", "train.stage_iters=1,1,1,1", "--no-progress"]) == 0
    assert "train.stage_iters is given and wins" in capsys.readouterr().out and not (out2 / "plan.json").exists()
    assert main(["train", "--data", str(scene), "--preset", "tiny", "--out", str(tmp_path / "r3"), "--minutes", "0",
                 "--no-progress"]) == 2


def test_the_demo_replays_a_number_of_iterations_and_keeps_its_plan(tmp_path, capsys, monkeypatch):
    import tlnet.demo as demo
    import tlnet.training

    trained = {}

    def fake_train(cfg, data, split, run_dir, **kw):  # the schedule each model gets, no training
        trained[cfg.model.mode] = tuple(cfg.train.stage_iters)
        raise KeyboardInterrupt  # stop the demo here: the plan is what is tested

    monkeypatch.setattr(tlnet.training, "train", fake_train)
    out = tmp_path / "demo"
    (out / "data" / "ImageSets").mkdir(parents=True)
    (out / "data" / "ImageSets" / "val.txt").write_text("000000\n")
    with pytest.raises(KeyboardInterrupt):
        demo.run_demo(out, progress=False, iterations=16)
    assert trained == {"mono": (2, 3, 9, 2)}  # the base run, a mono model
    printed = capsys.readouterr().out
    assert "demo plan: base: 16 iterations (2,3,9,2)" in printed
    assert "demo plan: stereo: 40 iterations (0,0,33,7), from mono" in printed
    assert "demo plan: mono: 40 iterations (0,0,33,7), from base" in printed
    # mono from the base's weights, TLNet from mono's: FINE_SHARE of its iterations (at least
    # 40) in the proportions 0:0:5:1
    recorded = json.loads((out / "plan.json").read_text())
    assert recorded["stage_iters"] == {"base": [2, 3, 9, 2], "mono": [0, 0, 33, 7], "stereo": [0, 0, 33, 7]}
    assert json.loads((out / "base" / "plan.json").read_text())["stage_iters"] == {"base": [2, 3, 9, 2]}
    # another --iterations in the same folder is refused (its models may be trained already)
    with pytest.raises(TLNetError, match="holds another plan"):
        demo.run_demo(out, progress=False, iterations=20)
    # a resumed demo keeps the recorded plan, whatever its budget; an explicit schedule wins
    trained.clear()
    with pytest.raises(KeyboardInterrupt):
        demo.run_demo(out, progress=False, minutes=0.001)
    assert trained == {"mono": (2, 3, 9, 2)}
    trained.clear()
    with pytest.raises(KeyboardInterrupt):
        demo.run_demo(out, progress=False, minutes=10, overrides=["train.stage_iters=1,1,1,1"])
    assert trained == {"mono": (1, 1, 1, 1)}


def test_the_demo_continues_mono_from_a_base_model_and_tlnet_from_mono_unless_an_older_plan_says_otherwise(
        tmp_path, monkeypatch):
    import time

    import tlnet.demo as demo
    import tlnet.training

    runs = []
    monkeypatch.setattr(tlnet.training, "train", lambda cfg, data, split, run_dir, **kw: runs.append(
        (run_dir.name, cfg.model.mode, tuple(cfg.train.stage_iters), kw.get("init"))))
    plan = {"iterations": 16, "stage_iters": demo.stage_plan(16, DEMO)}
    demo._train_models(tmp_path, tmp_path / "data", [], False, {}, plan=plan)
    base, mono = tmp_path / "base" / "final.pt", tmp_path / "mono" / "final.pt"
    assert runs == [("base", "mono", (2, 3, 9, 2), None), ("mono", "mono", (0, 0, 33, 7), base),
                    ("stereo", "stereo", (0, 0, 33, 7), mono)]
    # a plan recorded before the base run trained both from scratch: replayed so
    runs.clear()
    demo._train_models(tmp_path / "old", tmp_path / "data", [], False, {},
                       plan={"iterations": 16, "stage_iters": {"mono": (2, 3, 9, 2), "stereo": (2, 3, 9, 2)}})
    assert [(r, init) for r, _, _, init in runs] == [("mono", None), ("stereo", None)]
    # the budget: the base's iterations and FINE_SHARE times as many of mono's and TLNet's
    # (TLNet's steps 1.75 times mono's, whatever a probe of TLNet would say: it is not run) fill it
    probed = []
    monkeypatch.setattr(budget, "probe_seconds", lambda cfg, *a, **k: probed.append(cfg.model.mode) or [1.0] * 4)
    monkeypatch.setattr(budget, "probe_inference_seconds", lambda *a, **k: 0.0)
    (tmp_path / "data" / "ImageSets").mkdir(parents=True)
    (tmp_path / "data" / "ImageSets" / "val.txt").write_text("000000\n")
    planned = demo.plan_schedule(tmp_path, tmp_path / "data", 0, [], 10.0, time.time())
    assert probed == ["mono"] and planned["stage_seconds"]["stereo"] == [1.75] * 4
    # 0.95 x (600 s - 20 s for the report) / (1 s + share x 1 s + share x 1.75 s) per base iteration
    base = int(0.95 * 580 / (1.0 + 2.75 * demo.FINE_SHARE))
    assert sum(planned["stage_iters"]["base"]) == base > 40
    assert planned["stage_iters"] == demo.stage_plan(base, DEMO)
    assert sum(planned["stage_iters"]["stereo"]) == sum(planned["stage_iters"]["mono"]) == round(demo.FINE_SHARE * base)


def test_a_measured_demo_sizes_mono_and_tlnet_again_once_the_base_model_is_trained(tmp_path, monkeypatch):
    import time

    import tlnet.demo as demo
    import tlnet.training

    runs, probes = [], []
    monkeypatch.setattr(tlnet.training, "train", lambda cfg, data, split, run_dir, **kw: runs.append(
        (run_dir.name, tuple(cfg.train.stage_iters))))

    def probe(cfg, *a, init=None, **k):  # trained steps (from the base's weights) cost half the untrained ones
        probes.append((cfg.model.mode, init))
        return [0.5 if init else 1.0] * 4

    monkeypatch.setattr(budget, "probe_seconds", probe)
    plan = {"minutes": 10.0, "rest_seconds": 20.0, "stage_iters": demo.stage_plan(100, DEMO), "lines": ["base: x"]}
    t0 = time.time() - 100.0  # the data and the base model took 100 s of the 600
    timing = {"train_base_s": 90.0}  # as if this call had trained it
    (tmp_path / "base").mkdir()
    (tmp_path / "base" / "final.pt").touch()
    # its logged steps: 0.25 s an iteration in stages 2-4 (the jumps as a stage begins, e.g.
    # a validation, are left out); the probe, which would say 0.5, is not asked
    rows = [(20, 1, 5), (40, 1, 10), (60, 2, 100), (80, 2, 105), (100, 3, 200), (120, 3, 205), (140, 4, 300),
            (160, 4, 305)]
    (tmp_path / "base" / "metrics.csv").write_text("iteration,stage,seconds\n" + "".join(
        f"{i},{st},{sec}\n" for i, st, sec in rows))
    assert budget.logged_seconds(tmp_path / "base" / "metrics.csv") == {1: 0.25, 2: 0.25, 3: 0.25, 4: 0.25}
    new = demo._train_models(tmp_path, tmp_path / "data", [], False, timing, plan=plan, t0=t0)
    base = tmp_path / "base" / "final.pt"
    assert probes == []
    # mono's logged 0.25 s and TLNet's 1.75 times that (demo.STEREO_STEP_COST): 0.92 x (600 -
    # 100 - 20 s) (demo.FINE_MARGIN) over 0.25 + 0.4375 s an iteration of the two, 642 each (to
    # the second, since the test's own time counts against the budget)
    fine = new["fine_iterations"]
    assert demo.STEREO_STEP_COST == 1.75 and demo.FINE_MARGIN == 0.92 and new["fine_stage_seconds"]["stereo"] == [0.4375] * 4
    assert 635 <= fine <= 642 and new["stage_iters"]["mono"] == new["stage_iters"]["stereo"]
    assert sum(new["stage_iters"]["mono"]) == fine and new["stage_iters"]["base"] == plan["stage_iters"]["base"]
    assert runs == [("mono", new["stage_iters"]["mono"]), ("stereo", new["stage_iters"]["stereo"])]
    assert budget.read_plan(tmp_path / "plan.json")["fine_iterations"] == fine
    assert demo.replay_command(new) == f"--iterations 100,{fine}"
    assert "sized after base" in new["lines"][1] and new["lines"][0] == "base: x"
    # a replayed plan (no budget), or a base model trained by an earlier call, is not sized again
    probes.clear()
    assert demo._train_models(tmp_path, tmp_path / "data", [], False, {}, plan=plan, t0=t0) is plan
    replayed = {"iterations": 100, "stage_iters": demo.stage_plan(100, DEMO, 250)}
    assert demo._train_models(tmp_path, tmp_path / "data", [], False, timing, plan=replayed, t0=t0) is replayed
    assert probes == [] and sum(replayed["stage_iters"]["stereo"]) == 250
    # a base without a log: mono probed from its weights (0.5 s), TLNet 1.75 times that; a plan
    # recorded without its rest sets a minute aside: 0.92 x (600 - 100 - 60 s) / 1.375 s, 294 each
    (tmp_path / "base" / "metrics.csv").unlink()
    (tmp_path / "plan.json").unlink()
    older = {k: v for k, v in plan.items() if k != "rest_seconds"}
    new = demo._train_models(tmp_path, tmp_path / "data", [], False, timing, plan=older, t0=t0)
    assert probes == [("mono", base)] and 289 <= new["fine_iterations"] <= 294


def test_demo_iterations_take_n_or_n_comma_m(tmp_path, capsys):
    for bad in ("0", "10,0", "a", "1,2,3"):
        with pytest.raises(SystemExit) as err:
            main(["demo", "--out", str(tmp_path / "d"), "--iterations", bad])
        assert err.value.code == 2
    assert "expected N or N,M" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_logged_seconds_skip_a_resumed_runs_restarted_clock(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text("iteration,stage,seconds\n10,3,1.0\n20,3,3.0\n30,3,0.5\n40,3,1.5\n50,3,3.5\n")
    # 0.2, (the clock restarted: left out), 0.1, 0.2 s an iteration: median 0.2
    assert budget.logged_seconds(path) == {3: pytest.approx(0.2)}
    assert budget.logged_seconds(tmp_path / "none.csv") == {}
    path.write_text("iteration,stage\n10,3\n")
    assert budget.logged_seconds(path) == {}
