"""Reports against a database of synthetic runs whose every number is known in advance.

The database is written row by row through the models of aectl/db.py (no queue, no worker), and
every expected value below is computed by hand from the evaluation arrays the builder stored.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import math
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session

from aectl.config import RunConfig
from aectl.db import Config, Evaluation, Job, Result, Sweep, SweepMember, init_schema, make_engine, pack
from aectl.reports import Selection, load_study, open_database
from aectl.reports.curves import LearningCurve, learning_curve, moving_average
from aectl.reports.data import ReportError, load_curves
from aectl.reports.figures import curves_figure, sensitivity_figure
from aectl.reports.selection import Variant, best_settings, sensitivity, setting_scores, shortfalls, variants
from aectl.reports.tables import best_params_table, format_sci, format_score, render
from aectl.reports.thesis import agreement, compare_table, grid_steps, row_for, thesis_rows
from aectl.reports.uncertainty import (
    Interval,
    IntervalError,
    bootstrap_interval,
    generator,
    interval_of,
    parse_interval,
    win_probabilities,
)

AECTL = shutil.which("aectl") or str(Path(sys.executable).with_name("aectl"))
EVAL_EVERY = 5
RUNS = 3


class SyntheticDB:
    """Writes sweeps, configs, memberships, jobs, results and evaluations; remembers every curve."""

    def __init__(self, url: str):
        self.engine = make_engine(url)
        init_schema(self.engine)
        self.curves: dict[tuple[str, int], np.ndarray] = {}   # (config_id, seed) -> evaluation means
        self.diverged: set[tuple[str, int]] = set()
        self.params: dict[str, dict] = {}

    def sweep(self, name: str, labels: list[str], source: str = "test", scale: dict | None = None,
              include: list[str] | None = None) -> int:
        spec = json.dumps({"name": name, "experiments": [{"label": label} for label in labels],
                           **({"include": include} if include else {})})
        return self._add(Sweep(name=name, description="", source=source, spec=spec,
                               scale=json.dumps(scale or {}), created_at=time.time())).id

    def config(self, agent: str, env: str, params: dict) -> str:
        spec = json.dumps({"agent": agent, "env": env, "env_id": env, "env_kwargs": {}, "params": params,
                           "protocol": {"eval_every": EVAL_EVERY}}, sort_keys=True, separators=(",", ":"))
        return self._config_row(agent, env, spec, params)

    def _config_row(self, agent: str, env: str, spec: str, params: dict) -> str:
        config_id = hashlib.sha256(spec.encode()).hexdigest()[:16]
        self._add(Config(id=config_id, agent=agent, env=env, spec=spec))
        self.params[config_id] = params
        return config_id

    def member(self, sweep_id: int, config_id: str, label: str, runs: int = RUNS) -> None:
        self._add(SweepMember(sweep_id=sweep_id, config_id=config_id, label=label, runs=runs))

    def run(self, config_id: str, seed: int, evals, *, diverged: bool = False, state: str = "done",
            with_result: bool = True, episodes: tuple | None = None) -> int:
        evals = np.asarray(evals, dtype=float)
        returns, lengths = episodes if episodes is not None else ([], [])
        job = self._add(Job(config_id=config_id, seed=seed, state=state, attempts=1, created_at=time.time()))
        if not with_result:
            return job.id
        with Session(self.engine) as session:
            session.add(Result(job_id=job.id, score=float(np.mean(evals)), last_half=0.0,
                               final=float(evals[-1]),
                               diverged=diverged, num_evals=len(evals), steps=EVAL_EVERY * (len(evals) - 1),
                               wall_time=1.0, steps_per_s=1.0, episode_returns=pack(returns, "f8"),
                               episode_lengths=pack(lengths, "i4"), provenance="{}"))
            session.flush()
            session.add_all([Evaluation(job_id=job.id, idx=i, step=EVAL_EVERY * i, mean=float(v), std=0.0)
                             for i, v in enumerate(evals)])
            session.commit()
        if state == "done":
            self.curves[(config_id, seed)] = evals
            if diverged:
                self.diverged.add((config_id, seed))
        return job.id

    def _add(self, row):
        with Session(self.engine, expire_on_commit=False) as session:
            session.add(row)
            session.commit()
            return row


def _curve(level: float, seed: int, n: int = 8) -> np.ndarray:
    """A rising curve whose level sets the score; the seed wiggles it so runs differ."""
    steps = np.arange(n)
    return level * (1 - np.exp(-steps / 3.0)) + 0.05 * np.sin(steps + 1.7 * seed) + 0.01 * seed


def build_study(url: str) -> tuple[SyntheticDB, dict[str, str]]:
    """Four variants on Bimodal in sweep 'toy', and a small Pendulum sweep 'other'."""
    db = SyntheticDB(url)
    toy = db.sweep("toy", ["AE", "AC", "Tie", "NAF"])
    ids: dict[str, str] = {}

    # AE: a 2x2 grid; the best-looking setting (1e-2, 1e-1) has a diverged run and must lose.
    levels = {(1e-3, 1e-2): 0.9, (1e-3, 1e-1): 1.2, (1e-2, 1e-2): 1.0, (1e-2, 1e-1): 1.45}
    for (actor_lr, expert_lr), level in levels.items():
        cid = db.config("ae", "Bimodal", {"actor_lr": actor_lr, "expert_lr": expert_lr, "gamma": 0.99})
        ids[f"ae {actor_lr} {expert_lr}"] = cid
        db.member(toy, cid, "AE")
        for seed in range(RUNS):
            if (actor_lr, expert_lr) == (1e-2, 1e-2) and seed == 2:
                db.run(cid, seed, [], state="running", with_result=False)     # unfinished: not counted
                continue
            diverged = (actor_lr, expert_lr) == (1e-2, 1e-1) and seed == 1
            db.run(cid, seed, _curve(level, seed, n=3 if diverged else 8), diverged=diverged)
    db.run(ids["ae 0.001 0.01"], RUNS, _curve(99.0, 0))      # a seed the sweep does not own

    # AC: actor_lr fixed (not swept); critic_lr = 1.0 diverges in two of three runs.
    for critic_lr, level in ((1e-2, 1.1), (1.0, 1.3)):
        cid = db.config("ac", "Bimodal", {"actor_lr": 1e-3, "critic_lr": critic_lr})
        ids[f"ac {critic_lr}"] = cid
        db.member(toy, cid, "AC")
        for seed in range(RUNS):
            db.run(cid, seed, _curve(level, seed), diverged=critic_lr == 1.0 and seed < 2)

    # Tie: two settings with identical runs; the smaller config id must win.
    for expert_lr in (1e-2, 1e-1):
        cid = db.config("qt_opt", "Bimodal", {"expert_lr": expert_lr})
        ids[f"tie {expert_lr}"] = cid
        db.member(toy, cid, "Tie")
        for seed in range(RUNS):
            db.run(cid, seed, _curve(1.0, seed))

    # NAF: a swept parameter that is not a learning rate; a failed job's stale result is ignored.
    for scale, level in ((0.1, 1.05), (1.0, 0.7)):
        cid = db.config("naf", "Bimodal", {"expert_lr": 1e-2, "exploration_scale": scale})
        ids[f"naf {scale}"] = cid
        db.member(toy, cid, "NAF")
        for seed in range(RUNS):
            if scale == 0.1 and seed == 2:
                db.run(cid, seed, _curve(50.0, seed), state="failed")
            else:
                db.run(cid, seed, _curve(level, seed))

    # A second sweep on another env, built from a real RunConfig, to check selection by sweep/env.
    other = db.sweep("other", ["AE"])
    for actor_lr in (1e-4, 1e-3):
        config = RunConfig.build("ae", "Bimodal", {"actor_lr": actor_lr})
        cid = db._config_row("ae", "Pendulum", config.canonical_json(), config.params)
        ids[f"other {actor_lr}"] = cid
        db.member(other, cid, "AE", runs=2)
        for seed in range(2):
            db.run(cid, seed, _curve(-100.0 * (1 + actor_lr * 1e3), seed, n=12))
    db.engine.dispose()
    return db, ids


@pytest.fixture(scope="module")
def study_db(tmp_path_factory):
    path = tmp_path_factory.mktemp("reports") / "study.db"
    db, ids = build_study(f"sqlite:///{path}")
    return path, db, ids


def _expected(db: SyntheticDB, config_id: str, runs: int = RUNS):
    """Hand computation of a setting: (score, se, n, diverged) from the stored curves."""
    scores = [float(np.mean(db.curves[(config_id, s)])) for s in range(runs) if (config_id, s) in db.curves]
    diverged = sum((config_id, s) in db.diverged for s in range(runs))
    if diverged:
        return -math.inf, math.nan, len(scores), diverged
    se = statistics.stdev(scores) / math.sqrt(len(scores)) if len(scores) > 1 else math.nan
    return statistics.fmean(scores), se, len(scores), 0


@pytest.fixture(scope="module")
def toy(study_db):
    path, db, ids = study_db
    engine = open_database(f"sqlite:///{path}")
    study = load_study(engine, Selection(sweep="toy"))
    yield engine, study, variants(study), setting_scores(study), db, ids
    engine.dispose()


def _row(frame, **where):
    mask = np.ones(len(frame), dtype=bool)
    for key, value in where.items():
        mask &= (frame[key] == value).to_numpy()
    assert mask.sum() == 1, where
    return frame[mask].iloc[0]


def test_setting_scores_are_means_over_finished_owned_runs(toy):
    _, _, _, scores, db, ids = toy
    for name in ("ae 0.001 0.01", "ae 0.001 0.1", "ae 0.01 0.01", "ac 0.01", "naf 0.1", "naf 1.0"):
        row = _row(scores, config_id=ids[name])
        score, se, n, diverged = _expected(db, ids[name])
        assert row["score"] == pytest.approx(score, rel=1e-12), name
        assert row["se"] == pytest.approx(se, rel=1e-9), name
        assert (row["runs"], row["diverged"]) == (n, diverged), name
    # the unowned seed (score ~99) and the failed job's result (~50) never enter a score
    assert _row(scores, config_id=ids["ae 0.001 0.01"])["runs"] == RUNS
    assert _row(scores, config_id=ids["naf 0.1"])["runs"] == 2
    assert _row(scores, config_id=ids["ae 0.01 0.01"])["runs"] == 2


def test_diverged_run_makes_its_setting_the_worst(toy):
    _, _, _, scores, db, ids = toy
    poisoned = _row(scores, config_id=ids["ae 0.01 0.1"])
    assert poisoned["score"] == -math.inf and poisoned["diverged"] == 1 and poisoned["runs"] == RUNS
    # its finite runs are the best of the grid, and it still ranks last
    finite = [float(np.mean(db.curves[(ids["ae 0.01 0.1"], s)])) for s in (0, 2)]
    others = [_expected(db, ids[n])[0] for n in ("ae 0.001 0.01", "ae 0.001 0.1", "ae 0.01 0.01")]
    assert min(finite) > max(others)
    ae = scores[scores["label"] == "AE"]
    assert ae["config_id"].iloc[-1] == ids["ae 0.01 0.1"]


def test_best_settings_match_hand_computation(toy):
    _, study, chosen, scores, db, ids = toy
    best = best_settings(scores).set_index("label")
    assert [v.label for v in chosen] == ["AE", "AC", "Tie", "NAF"]       # the sweep file's order
    candidates = {"AE": ["ae 0.001 0.01", "ae 0.001 0.1", "ae 0.01 0.01", "ae 0.01 0.1"],
                  "AC": ["ac 0.01", "ac 1.0"], "NAF": ["naf 0.1", "naf 1.0"]}
    for label, names in candidates.items():
        hand = max(names, key=lambda n: _expected(db, ids[n])[0])
        assert best.loc[label, "config_id"] == ids[hand], label
        assert best.loc[label, "score"] == pytest.approx(_expected(db, ids[hand])[0], rel=1e-12)
    assert best.loc["AE", "config_id"] == ids["ae 0.001 0.1"]
    # a tie goes to the smaller config id, whatever order the rows came in
    assert _expected(db, ids["tie 0.01"])[0] == _expected(db, ids["tie 0.1"])[0]
    assert best.loc["Tie", "config_id"] == min(ids["tie 0.01"], ids["tie 0.1"])
    shuffled = setting_scores(type(study)(study.members.sample(frac=1, random_state=3), study.params,
                                          study.runs.sample(frac=1, random_state=4), study.label_order,
                                          study.sweeps))
    assert best_settings(shuffled).set_index("label")["config_id"].to_dict() == best["config_id"].to_dict()


def test_swept_parameters_are_those_with_several_values(toy):
    _, _, chosen, _, _, _ = toy
    swept = {v.label: v.swept for v in chosen}
    assert swept == {"AE": ("actor_lr", "expert_lr"), "AC": ("critic_lr",), "Tie": ("expert_lr",),
                     "NAF": ("exploration_scale",)}


def test_sensitivity_values_and_standard_errors(toy):
    _, study, chosen, scores, db, ids = toy
    sens = sensitivity(study, scores, chosen, "expert_lr")
    ae = sens[sens["label"] == "AE"]
    assert list(ae["value"]) == [1e-2, 1e-1]
    # expert_lr = 1e-2: best over actor_lr of (1e-3: 0.9-level, 1e-2: 1.0-level with 2 runs)
    hand = max(("ae 0.001 0.01", "ae 0.01 0.01"), key=lambda n: _expected(db, ids[n])[0])
    score, se, n, _ = _expected(db, ids[hand])
    assert (ae["score"].iloc[0], ae["se"].iloc[0], ae["runs"].iloc[0]) == (
        pytest.approx(score, rel=1e-12), pytest.approx(se, rel=1e-9), n)
    # expert_lr = 1e-1: the diverged setting loses to actor_lr = 1e-3
    score, se, _, _ = _expected(db, ids["ae 0.001 0.1"])
    assert ae["config_id"].iloc[1] == ids["ae 0.001 0.1"]
    assert ae["score"].iloc[1] == pytest.approx(score, rel=1e-12)
    assert ae["se"].iloc[1] == pytest.approx(se, rel=1e-9)
    # value_lr gathers expert_lr and critic_lr; a value whose only setting diverged scores -inf
    value = sensitivity(study, scores, chosen, "value_lr")
    assert set(value["label"]) == {"AE", "AC", "Tie"}
    ac = value[value["label"] == "AC"]
    assert list(ac["param"]) == ["critic_lr", "critic_lr"] and ac["score"].iloc[1] == -math.inf
    assert ac["diverged"].iloc[1] == 2
    with pytest.raises(ReportError, match="no selected variant sweeps 'tau'"):
        sensitivity(study, scores, chosen, "tau")


def test_sensitivity_figure_draws_each_variant(toy):
    _, study, chosen, scores, db, ids = toy
    sens = sensitivity(study, scores, chosen, "value_lr")
    figure = sensitivity_figure(sens, chosen)
    ax = figure.axes[0]
    assert ax.get_xscale() == "log"
    lines = {line.get_gid(): line for line in ax.lines}
    ae = sens[sens["label"] == "AE"]
    np.testing.assert_allclose(lines["score:AE"].get_xdata(), [1e-2, 1e-1])
    np.testing.assert_allclose(lines["score:AE"].get_ydata(), ae["score"], rtol=1e-12)
    assert {"score:AE", "score:AC", "score:Tie"} <= set(lines)
    # the error bar segments span score +- se
    bars = [c for c in ax.collections if c.get_gid() == "se:AE"]
    spans = sorted(tuple(sorted((seg[0][1], seg[1][1]))) for c in bars for seg in c.get_segments())
    np.testing.assert_allclose(spans, sorted((s - e, s + e) for s, e in zip(ae["score"], ae["se"])),
                               rtol=1e-12)
    # AC's diverged value is not dropped: NaN in the line, a marker at x = 1.0
    assert np.isnan(lines["score:AC"].get_ydata()[1])
    markers = [line for line in ax.lines if (line.get_gid() or "") == "diverged:AC"]
    assert len(markers) == 1 and markers[0].get_xdata()[0] == 1.0


def test_moving_average_is_a_trailing_window_mean():
    values = [1.0, 2.0, 4.0, 8.0, 16.0]
    np.testing.assert_allclose(moving_average(values, 3), [7 / 3, 14 / 3, 28 / 3])
    np.testing.assert_allclose(moving_average(values, 1), values)
    assert len(moving_average(values, 6)) == 0


def _setting_runs(engine, config_id: str):
    """The toy study's AE runs of one setting, their seeds by job id, and their evaluations."""
    runs = load_study(engine, Selection(sweep="toy", labels=("AE",))).runs
    mine = runs[runs["config_id"] == config_id]
    return mine, dict(zip(mine["job_id"], mine["seed"])), load_curves(engine, mine["job_id"])


def test_learning_curve_smooths_each_run_then_averages(toy):
    engine, _, _, scores, db, ids = toy
    cid = ids["ae 0.001 0.1"]
    mine, seeds, evaluations = _setting_runs(engine, cid)
    assert set(evaluations["job_id"]) == set(mine["job_id"])                 # only the runs asked for
    curve = learning_curve(evaluations, seeds, window=3)
    hand = []
    for seed in range(RUNS):
        y = db.curves[(cid, seed)]
        hand.append([(y[i - 2] + y[i - 1] + y[i]) / 3 for i in range(2, len(y))])
    hand = np.array(hand)
    np.testing.assert_array_equal(curve.steps, EVAL_EVERY * np.arange(2, 8))
    np.testing.assert_allclose(curve.mean, hand.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(curve.se, hand.std(axis=0, ddof=1) / math.sqrt(RUNS), rtol=1e-9)
    np.testing.assert_allclose(curve.runs[1][1], hand[1], rtol=1e-12)

    # a diverged run contributes the points it reached; later points average the others
    div = ids["ae 0.01 0.1"]
    _, seeds, evaluations = _setting_runs(engine, div)
    curve = learning_curve(evaluations, seeds, window=1)
    assert list(curve.count[:3]) == [3, 3, 3] and set(curve.count[3:]) == {2}
    np.testing.assert_allclose(curve.mean[5], (db.curves[(div, 0)][5] + db.curves[(div, 2)][5]) / 2)

    study = load_study(engine, Selection(sweep="toy", labels=("AE",)))
    figure = curves_figure([(v, curve) for v in variants(study)], {"Bimodal": True})
    ax = figure.axes[0]
    mean_line = [line for line in ax.lines if line.get_gid() == "mean:AE"]
    assert len(mean_line) == 1
    np.testing.assert_allclose(mean_line[0].get_ydata(), curve.mean)
    assert len([line for line in ax.lines if (line.get_gid() or "").startswith("run:AE:")]) == RUNS
    band = [c for c in ax.collections if c.get_gid() == "se:AE"][0]
    top = band.get_paths()[0].vertices[:, 1].max()
    finite = np.nan_to_num(curve.se)
    assert top == pytest.approx(np.nanmax(curve.mean + finite))


def test_curves_figure_without_runs_has_only_means(toy):
    engine, study, chosen, scores, _, _ = toy
    best = best_settings(scores)
    wanted = study.runs.merge(best[["sweep", "env", "label", "config_id"]])
    evaluations = load_curves(engine, wanted["job_id"])
    assert set(evaluations["job_id"]) == set(wanted["job_id"])
    curves = []
    for variant in chosen:
        mine = wanted[wanted["label"] == variant.label]
        curves.append((variant, learning_curve(evaluations, dict(zip(mine["job_id"], mine["seed"])), 1)))
    ax = curves_figure(curves, {"Bimodal": False}).axes[0]
    assert sorted(line.get_gid() for line in ax.lines) == sorted(
        [f"mean:{v.label}" for v in chosen] + ["reference:1.0",
                                               "reference:1.5"])     # Bimodal's optimum and trap


def _synthetic_curve(offset: float, runs: int = 3) -> LearningCurve:
    steps = np.arange(0, 50, 5)
    values = {seed: (steps, offset + 0.01 * steps + 0.1 * seed) for seed in range(runs)}
    stacked = np.stack([v for _, v in values.values()])
    return LearningCurve(steps, stacked.mean(0), stacked.std(0, ddof=1) / math.sqrt(runs),
                         np.full(len(steps), runs), values, window=1, diverged=0)


def test_many_bimodal_series_get_a_panel_each_and_few_share_one():
    def variant(i):
        return Variant("s", "Bimodal", f"V{i}", "ae", ("actor_lr",), f"V{i}")
    many = [(variant(i), _synthetic_curve(i)) for i in range(7)]
    figure = curves_figure(many, {"Bimodal": True}, title="Figure X")
    shown = [ax for ax in figure.axes if ax.get_visible()]
    assert len(shown) == 7 and len(figure.axes) == 8            # a 2 x 4 grid, one panel hidden
    for ax, (v, curve) in zip(shown, many):                     # each panel: one variant, its runs and mean
        assert ax.get_title() == f"{v.name}\n(3 runs)"
        assert {line.get_gid() for line in ax.lines} == {f"mean:{v.name}", "reference:1.0",
                                                         "reference:1.5"} | {
            f"run:{v.name}:{s}" for s in range(3)}
        mean_line = [line for line in ax.lines if line.get_gid() == f"mean:{v.name}"][0]
        np.testing.assert_allclose(mean_line.get_ydata(), curve.mean)
    assert shown[0].get_shared_y_axes().joined(shown[0], shown[6])   # comparable at a glance
    assert figure.get_suptitle().startswith("Figure X. Bimodal: best setting")
    few = curves_figure(many[:4], {"Bimodal": True})
    assert len(few.axes) == 1
    assert len([line for line in few.axes[0].lines if line.get_gid().startswith("mean:")]) == 4
    # without per-run lines (Pendulum, say) every series shares one panel, whatever their number
    assert len(curves_figure(many, {"Bimodal": False}).axes) == 1
    # the legend sits outside the panels, one for all
    assert len(few.legends) == 1 and few.axes[0].get_legend() is None
    # two panels: a series keeps its colour in both, the legend names it once, each title counts runs
    two = [(Variant("s", env, f"V{i}", "ae", (), f"V{i}"), _synthetic_curve(i, runs=2 + i))
           for env in ("Pendulum", "Hopper") for i in range(2)]
    figure = curves_figure(two, {})
    colours = [{line.get_gid(): line.get_color() for line in ax.lines} for ax in figure.axes]
    assert colours[0] == colours[1] and colours[0]["mean:V0"] != colours[0]["mean:V1"]
    assert [t.get_text() for t in figure.legends[0].get_texts()] == ["V0", "V1"]
    assert figure.axes[1].get_title() == "Hopper (2 to 3 runs)"
    two[3] = (two[3][0], dataclasses.replace(two[3][1], diverged=1))
    assert curves_figure(two, {}).axes[1].get_title() == "Hopper (2 to 3 runs, 1 diverged)"
    # a run of one evaluation is still visible: its point is marked
    single = _synthetic_curve(0)
    single = LearningCurve(single.steps[:1], single.mean[:1], single.se[:1], single.count[:1],
                           {0: (single.steps[:1], single.mean[:1])}, window=1, diverged=0)
    lines = curves_figure([(many[0][0], single)], {}).axes[0].lines
    assert [line.get_marker() for line in lines if line.get_gid() == "mean:V0"] == ["o"]


def test_shortfall_warnings_name_the_variants(toy):
    _, _, chosen, scores, _, _ = toy
    messages = shortfalls(scores, {v.key: v.name for v in chosen})
    assert len(messages) == 2
    assert messages[0].startswith("AE (Bimodal, sweep toy): 1 of 4 settings") and "fewest: 2" in messages[0]
    assert messages[1].startswith("NAF (Bimodal, sweep toy): 1 of 2 settings")


def test_best_params_table_formats(toy):
    _, study, chosen, scores, db, ids = toy
    table = best_params_table(study, chosen, best_settings(scores), scores)
    assert table.title == "Best settings: Bimodal (sweep toy), at full scale"
    rows = {row[0]: row for row in table.rows}
    assert rows["AE"][1:4] == ["1e-3", "1e-1", "-"]
    assert rows["AC"][1:4] == ["1e-3", "1e-2", "-"]
    assert rows["Tie"][1:4] == ["-", "1e-2" if ids["tie 0.01"] < ids["tie 0.1"] else "1e-1", "-"]
    assert rows["NAF"][1:4] == ["-", "1e-2", "exploration scale (0.1)"]
    assert rows["NAF"][5] == "2 of 3" and rows["AC"][7] == "2 of 6"
    score, se, _, _ = _expected(db, ids["ae 0.001 0.1"])
    assert rows["AE"][4] == format_score(score, se)
    out = io.StringIO()
    render([table], "latex", out)
    assert r"\begin{tabular}{lrrrrrrr}" in out.getvalue() and r"$\pm$" in out.getvalue()
    out = io.StringIO()
    render([table], "md", out)
    assert "| AE | 1e-3 | 1e-1 | - |" in out.getvalue()


def test_number_formats():
    assert [format_sci(v) for v in (5e-3, 0.1, 1.0, 5e-5, 2.5e-4)] == [
        "5e-3", "1e-1", "1e0", "5e-5", "2.5e-4"]
    assert format_score(1.48712, 0.01234) == "1.487 ± 0.012"
    assert format_score(-150.234, 5.3) == "-150.2 ± 5.3"
    assert format_score(-math.inf, math.nan) == "-inf"


def test_selection_by_sweep_env_and_label(study_db):
    path, db, ids = study_db
    engine = open_database(f"sqlite:///{path}")
    try:
        other = load_study(engine, Selection(env="Pendulum"))
        assert set(other.runs["sweep"]) == {"other"} and len(other.runs) == 4
        assert load_study(engine,
                          Selection(sweep="toy", labels=("AC", "NAF"))).members["label"].nunique() == 2
        with pytest.raises(ReportError, match="no sweep named 'nope'; known: other, toy"):
            load_study(engine, Selection(sweep="nope"))
        with pytest.raises(ReportError, match="no configs for env 'Hopper' in sweep 'toy'"):
            load_study(engine, Selection(sweep="toy", env="Hopper"))
        with pytest.raises(ReportError, match="no variant labelled 'XX'"):
            load_study(engine, Selection(sweep="toy", labels=("XX",)))
    finally:
        engine.dispose()


# -- the command line --------------------------------------------------------------------------
def test_cli_best_params_csv(study_db):
    path, db, ids = study_db
    before = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    proc = subprocess.run([AECTL, "best-params", "--db", f"sqlite:///{path}", "--sweep", "toy",
                           "--format", "csv"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    rows = {row["label"]: row for row in csv.DictReader(io.StringIO(proc.stdout))}
    assert list(rows) == ["AE", "AC", "Tie", "NAF"]
    score, se, n, _ = _expected(db, ids["ae 0.001 0.1"])
    ae = rows["AE"]
    assert (float(ae["actor_lr"]), float(ae["value_lr"]), ae["value_lr_param"]) == (1e-3, 1e-1, "expert_lr")
    assert float(ae["score"]) == pytest.approx(score, rel=1e-12)
    assert float(ae["se"]) == pytest.approx(se, rel=1e-9)
    assert tuple(int(ae[k]) for k in ("runs", "diverged", "all_diverged", "all_runs")) == (n, 0, 1, 11)
    assert rows["Tie"]["config_id"] == min(ids["tie 0.01"], ids["tie 0.1"])
    assert float(rows["NAF"]["exploration_scale"]) == 0.1 and rows["AE"]["exploration_scale"] == ""
    assert rows["AC"]["value_lr_param"] == "critic_lr" and int(rows["AC"]["all_diverged"]) == 2
    assert "AE (Bimodal, sweep toy): 1 of 4 settings have fewer finished runs" in proc.stderr
    assert hashlib.sha256(Path(path).read_bytes()).hexdigest() == before     # reports never write


def test_cli_user_errors_are_one_line(cli, study_db, tmp_path):
    path, _, _ = study_db
    db = f"sqlite:///{path}"
    cases = [
        (["best-params", "--db", db, "--sweep", "nope"], "no sweep named 'nope'"),
        (["best-params", "--db", f"sqlite:///{tmp_path / 'missing.db'}"], "no aectl database at"),
        (["best-params", "--db", db, "--format", "xml"], "unknown format 'xml'"),
        (["report", "sensitivity", "--db", db, "--out", str(tmp_path / "s.jpg")],
         "must end in .png, .pdf, .svg"),
        (["report", "sensitivity", "--db", db, "--sweep", "toy", "--param", "tau",
          "--out", str(tmp_path / "s.png")], "no selected variant sweeps 'tau'"),
        (["report", "curves", "--db", db, "--smooth", "0", "--out", str(tmp_path / "c.png")],
         "--smooth must be"),
    ]
    for args, message in cases:
        result = cli(*args)
        assert result.exit_code == 2, (args, result.output)
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1, (args, lines)
        assert lines[0].startswith("aectl: error: ") and message in lines[0], (args, lines)
    assert not (tmp_path / "missing.db").exists() and not (tmp_path / "s.png").exists()


def test_cli_reports_write_figures_and_tables(cli, study_db, tmp_path):
    path, db, ids = study_db
    out = tmp_path / "sens.svg"
    result = cli("report", "sensitivity", "--db", f"sqlite:///{path}", "--sweep", "toy",
                 "--param", "expert_lr", "--format", "csv", "--out", str(out))
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader(io.StringIO(result.stdout)))
    assert {(r["label"], float(r["value"])) for r in rows} == {("AE", 1e-2), ("AE", 1e-1),
                                                               ("Tie", 1e-2), ("Tie", 1e-1)}
    assert out.read_text().lstrip().startswith("<?xml")
    out = tmp_path / "curves.png"
    result = cli("report", "curves", "--db", f"sqlite:///{path}", "--sweep", "toy", "--label", "AE",
                 "--format", "md", "--out", str(out))
    assert result.exit_code == 0, result.output
    assert "| Bimodal | AE | actor_lr=1e-3, expert_lr=1e-1 |" in result.stdout
    assert out.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.postgres
def test_postgres_gives_the_same_best_settings(toy, pg_url):
    """The same rows in PostgreSQL (a private schema) give the same best settings and scores."""
    _, _, _, scores, _, _ = toy
    build_study(pg_url)
    engine = open_database(pg_url)
    try:
        pg_scores = setting_scores(load_study(engine, Selection(sweep="toy")))
    finally:
        engine.dispose()
    columns = ["label", "config_id", "runs", "diverged"]
    assert best_settings(pg_scores)[columns].values.tolist() == best_settings(scores)[columns].values.tolist()
    np.testing.assert_allclose(best_settings(pg_scores)["score"], best_settings(scores)["score"], rtol=1e-12)


# -- uncertainty ---------------------------------------------------------------------------------


def test_bootstrap_interval_is_seeded_and_matches_a_hand_resampling():
    sample = np.array([[1.0, 5.0], [2.0, 5.5], [3.0, 4.0], [4.0, 6.5], [10.0, 5.0]])   # 5 runs, 2 points
    boot = Interval("bootstrap", 0.9, 2000, seed=7)
    mean, se, low, high = interval_of(sample, boot, "known")
    again = interval_of(sample, boot, "known")
    np.testing.assert_array_equal(low, again[2])
    np.testing.assert_array_equal(high, again[3])
    wide = np.random.default_rng(0).normal(size=(20, 3))           # another seed, other draws
    assert not np.array_equal(interval_of(wide, boot, "known")[2],
                              interval_of(wide, Interval("bootstrap", 0.9, 2000, seed=8), "known")[2])
    np.testing.assert_allclose(mean, [4.0, 5.2])
    np.testing.assert_allclose(se, sample.std(axis=0, ddof=1) / math.sqrt(5))
    assert np.all(low < mean) and np.all(mean < high)
    assert np.all(low >= sample.min(axis=0)) and np.all(high <= sample.max(axis=0))
    # the same draws by hand: resample the 5 runs 2000 times, take the 5% and 95% order statistics
    picks = generator(7, "known").integers(0, 5, size=(2000, 5))
    means = np.sort(sample[picks].mean(axis=1), axis=0)
    np.testing.assert_allclose(low, means[math.floor(0.05 * 1999)])
    np.testing.assert_allclose(high, means[math.ceil(0.95 * 1999)])


def test_bootstrap_interval_covers_the_true_mean_at_about_its_level():
    rng = np.random.default_rng(0)
    samples = rng.normal(3.0, 2.0, size=(30, 400))          # 400 experiments of 30 runs, true mean 3
    low, high = bootstrap_interval(samples, 0.9, 1000, generator(1, "coverage"))
    covered = np.mean((low <= 3.0) & (3.0 <= high))
    assert 0.84 <= covered <= 0.95, covered


def test_interval_parsing():
    assert parse_interval("se") == Interval()
    assert parse_interval("bootstrap:0.9", 500, 3) == Interval("bootstrap", 0.9, 500, 3)
    assert parse_interval("bootstrap").level == 0.95
    for bad in ("bootstrap:1.5", "bootstrap:x", "jackknife", "se:0.9"):
        with pytest.raises(IntervalError):
            parse_interval(bad)


def test_learning_curve_band_is_the_bootstrap_when_asked(toy):
    engine, _, _, _, db, ids = toy
    cid = ids["ae 0.001 0.1"]
    _, seeds, evaluations = _setting_runs(engine, cid)
    plain = learning_curve(evaluations, seeds, window=1)
    np.testing.assert_allclose(plain.low, plain.mean - plain.se)
    boot = Interval("bootstrap", 0.95, 500, seed=1)
    first = learning_curve(evaluations, seeds, window=1, interval=boot, name="AE")
    second = learning_curve(evaluations, seeds, window=1, interval=boot, name="AE")
    np.testing.assert_array_equal(first.low, second.low)
    stacked = np.array([db.curves[(cid, s)] for s in range(RUNS)])
    assert np.all(first.low >= stacked.min(axis=0) - 1e-12)
    assert np.all(first.high <= stacked.max(axis=0) + 1e-12)
    np.testing.assert_allclose(first.mean, stacked.mean(axis=0))
    band = curves_figure([(variants(load_study(engine, Selection(sweep="toy", labels=("AE",))))[0], first)],
                         {"Bimodal": False}).axes[0].collections[0]
    assert band.get_paths()[0].vertices[:, 1].max() == pytest.approx(np.max(first.high))


def test_win_probabilities_clear_and_tied_settings():
    rng = generator(0, "test")
    clear = np.array([[1.0, 1.1, 0.9, 1.0, 1.05, 0.95], [2.0, 2.1, 1.9, 2.0, 2.05, 1.95]])
    np.testing.assert_allclose(win_probabilities(clear, 1000, rng), [0.0, 1.0])
    tied = np.array([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], [6.0, 5.0, 4.0, 3.0, 2.0, 1.0], [0.0] * 6])
    p = win_probabilities(tied, 2000, rng)
    assert p[2] == 0.0 and p.sum() == pytest.approx(1.0)
    assert 0.35 < p[0] < 0.65 and 0.35 < p[1] < 0.65
    # a diverged run (-inf) makes a resample's mean -inf; a missing seed (NaN) is only left out
    risky = np.array([[5.0, 5.0, -np.inf, 5.0], [1.0, 1.0, 1.0, np.nan]])
    p = win_probabilities(risky, 4000, generator(1, "risky"))
    assert p[0] == pytest.approx(0.75 ** 4, abs=0.03)        # wins when seed 2 is never drawn


@pytest.fixture(scope="module")
def boot_db(tmp_path_factory):
    """One variant with a clear best setting, one with two statistically tied settings."""
    path = tmp_path_factory.mktemp("boot") / "boot.db"
    db = SyntheticDB(f"sqlite:///{path}")
    sweep = db.sweep("boot", ["Clear", "Tied"])
    ids = {}
    for lr, level in ((1e-3, 0.5), (1e-2, 1.4), (1e-1, 0.6)):
        ids[f"clear {lr}"] = cid = db.config("qt_opt", "Bimodal", {"expert_lr": lr})
        db.member(sweep, cid, "Clear", runs=6)
        for seed in range(6):
            db.run(cid, seed, np.full(4, level + 0.01 * seed))
    offsets = [0.3, -0.2, 0.1, -0.1, 0.2, -0.3]
    for lr, sign in ((1e-3, 1), (1e-2, -1)):
        ids[f"tied {lr}"] = cid = db.config("qt_opt", "Bimodal", {"expert_lr": lr, "num_elites": 5})
        db.member(sweep, cid, "Tied", runs=6)
        for seed in range(6):
            db.run(cid, seed, np.full(4, 1.0 + sign * offsets[seed]))
    db.engine.dispose()
    engine = open_database(f"sqlite:///{path}")
    yield engine, ids, path
    engine.dispose()


def test_best_setting_bootstrap_lists_the_likely_winners(boot_db):
    from aectl.reports.selection import best_setting_bootstrap

    engine, ids, _ = boot_db
    study = load_study(engine, Selection(sweep="boot"))
    chosen, scores = variants(study), setting_scores(study)
    wins = best_setting_bootstrap(study, scores, chosen, 1000, seed=0)
    clear = wins[wins["label"] == "Clear"]
    assert list(clear["config_id"]) == [ids["clear 0.01"]] and clear["probability"].iloc[0] == 1.0
    tied = wins[wins["label"] == "Tied"].set_index("config_id")["probability"]
    assert set(tied.index) == {ids["tied 0.001"], ids["tied 0.01"]}
    assert tied.sum() == pytest.approx(1.0) and tied.min() > 0.25
    again = best_setting_bootstrap(study, scores, chosen, 1000, seed=0)
    pd_equal = again.reset_index(drop=True).equals(wins.reset_index(drop=True))
    assert pd_equal


def test_cli_best_params_bootstrap(cli, boot_db):
    _, ids, path = boot_db
    result = cli("best-params", "--db", f"sqlite:///{path}", "--bootstrap", "500", "--format", "json")
    assert result.exit_code == 0, result.output
    records = {r["label"]: r for r in json.loads(result.stdout)}
    assert [w["config_id"] for w in records["Clear"]["bootstrap_wins"]] == [ids["clear 0.01"]]
    wins = {w["config_id"] for w in records["Tied"]["bootstrap_wins"]}
    assert wins == {ids["tied 0.001"], ids["tied 0.01"]}
    result = cli("best-params", "--db", f"sqlite:///{path}", "--bootstrap", "500", "--format", "md")
    assert "| Clear | expert_lr=1e-2 | 1.00 |" in result.stdout


# -- sensitivity reducers ------------------------------------------------------------------------
def test_slice_reducer_holds_the_other_parameters_at_the_best_setting(toy):
    _, study, chosen, scores, db, ids = toy
    best = sensitivity(study, scores, chosen, "expert_lr")
    sliced = sensitivity(study, scores, chosen, "expert_lr", reduce="slice")
    ae_best, ae_slice = best[best["label"] == "AE"], sliced[sliced["label"] == "AE"]
    # overall best of AE is actor_lr=1e-3, expert_lr=1e-1: the slice holds actor_lr at 1e-3
    assert list(ae_slice["config_id"]) == [ids["ae 0.001 0.01"], ids["ae 0.001 0.1"]]
    assert list(ae_slice["score"]) == [pytest.approx(_expected(db, ids["ae 0.001 0.01"])[0], rel=1e-12),
                                       pytest.approx(_expected(db, ids["ae 0.001 0.1"])[0], rel=1e-12)]
    assert set(ae_slice["held"]) == {"actor_lr=0.001"}
    # the best reducer picks actor_lr=1e-2 at expert_lr=1e-2, where it scores higher
    assert ae_best["config_id"].iloc[0] == ids["ae 0.01 0.01"] != ae_slice["config_id"].iloc[0]
    # along actor_lr the slice holds expert_lr=1e-1, where actor_lr=1e-2 diverged: -inf, not dropped
    along = sensitivity(study, scores, chosen, "actor_lr", reduce="slice")
    along = along[along["label"] == "AE"]
    assert list(along["config_id"]) == [ids["ae 0.001 0.1"], ids["ae 0.01 0.1"]]
    assert along["score"].iloc[1] == -math.inf
    with pytest.raises(ReportError, match="unknown reducer"):
        sensitivity(study, scores, chosen, "expert_lr", reduce="mean")


def test_sensitivity_bootstrap_intervals_bracket_each_point(toy):
    _, study, chosen, scores, db, ids = toy
    boot = Interval("bootstrap", 0.95, 400, seed=2)
    sens = sensitivity(study, scores, chosen, "expert_lr", interval=boot)
    again = sensitivity(study, scores, chosen, "expert_lr", interval=boot)
    np.testing.assert_array_equal(sens["ci_low"], again["ci_low"])
    row = sens[(sens["label"] == "AE")].iloc[1]
    run_scores = [float(np.mean(db.curves[(ids["ae 0.001 0.1"], s)])) for s in range(RUNS)]
    assert (min(run_scores) - 1e-12 <= row["ci_low"] <= row["score"] <= row["ci_high"]
            <= max(run_scores) + 1e-12)
    plain = sensitivity(study, scores, chosen, "expert_lr")
    np.testing.assert_allclose(plain["ci_high"] - plain["score"], plain["se"])


# -- the study's tables beside ours ---------------------------------------------------------------


def test_thesis_tables_are_shipped_whole():
    rows = thesis_rows()
    per_table = [sum(r.table == t for r in rows) for t in ("A.1", "A.2", "A.3", "A.4", "A.5")]
    assert per_table == [15, 13, 13, 13, 13]
    naf = row_for("Bimodal", "NAF", "naf")
    assert (naf.value_lr, naf.others) == (1e-2, (("exploration_scale", 0.1),))
    assert row_for("Bimodal", "Actor-Expert", "ae").algorithm == "Actor-Expert (together)"
    assert row_for("Pendulum", "Actor-Critic", "ac").algorithm == "Actor-Critic (sample action)"
    assert row_for("Bimodal", "Actor-Expert", "ddpg") is None          # a label never crosses agents
    assert row_for("Ant", "Soft Actor-Critic (mean action)", "sac").actor_lr == 1e-5


def test_grid_steps_and_agreement():
    grid = [1e-3, 5e-3, 1e-2, 5e-2, 1e-1, 5e-1, 1.0]
    assert grid_steps(5e-2, 5e-2, grid) == 0 and grid_steps(1e-1, 5e-2, grid) == 1
    assert grid_steps(1e-3, 5e-2, grid) == 3
    # a coarse grid of ours still has neighbours: 1e-2 and 1.0 lie either side of the study's 5e-2
    assert grid_steps(1e-2, 5e-2, [1e-3, 1e-2, 1.0]) == 1 and grid_steps(1e-3, 5e-2, [1e-3, 1e-2, 1.0]) == 2
    assert agreement(0.1, 0.1, []) == ("exact", 0) and agreement(100, 1000.0, []) == ("different", None)
    assert agreement(None, 1e-3, grid) == ("missing", None) and agreement(1e-3, None, grid) == (None, None)


def test_compare_marks_agreement(tmp_path):
    db = SyntheticDB(f"sqlite:///{tmp_path / 'compare.db'}")
    sweep = db.sweep("cmp", ["Actor-Expert", "QT-Opt", "NAF", "Mine"], scale={"runs": 2})
    ids = {}

    def grid(label, agent, settings, best):
        for params in settings:
            cid = db.config(agent, "Bimodal", params)
            ids[(label, tuple(sorted(params.items())))] = cid
            db.member(sweep, cid, label, runs=2)
            for seed in range(2):
                db.run(cid, seed, np.full(3, 2.0 if params == best else 1.0) + 0.01 * seed)

    ae_best = {"actor_lr": 5e-3, "expert_lr": 5e-2}
    grid("Actor-Expert", "ae", [ae_best, {"actor_lr": 1e-3, "expert_lr": 5e-2}], ae_best)     # exact
    grid("QT-Opt", "qt_opt", [{"expert_lr": 5e-2}, {"expert_lr": 1e-1}], {"expert_lr": 5e-2})  # one step
    naf_best = {"expert_lr": 1e-3, "exploration_scale": 0.1}
    grid("NAF", "naf", [naf_best, {"expert_lr": 1e-2, "exploration_scale": 1.0}], naf_best)   # 2 steps
    grid("Mine", "ddpg", [{"actor_lr": 1e-3, "critic_lr": 1e-2}, {"actor_lr": 1e-2, "critic_lr": 1e-2}],
         {"actor_lr": 1e-3, "critic_lr": 1e-2})
    again = db.sweep("cmp-again", ["QT-Opt"], scale={"runs": 2})        # the same QT-Opt runs, again
    for key, cid in ids.items():
        if key[0] == "QT-Opt":
            db.member(again, cid, "QT-Opt", runs=2)
    db.engine.dispose()
    engine = open_database(f"sqlite:///{tmp_path / 'compare.db'}")
    try:
        study = load_study(engine, Selection())
        table, notes = compare_table(study, variants(study), best_settings(setting_scores(study)))
    finally:
        engine.dispose()
    records = {r["label"]: r for r in table.records}
    assert (records["Actor-Expert"]["algorithm"],
            records["Actor-Expert"]["agreement"]) == ("Actor-Expert (together)", "exact")
    assert records["QT-Opt"]["value_lr_agreement"] == "one step"
    assert records["QT-Opt"]["agreement"] == "one step"
    assert records["QT-Opt"]["actor_lr_agreement"] is None
    assert records["NAF"]["value_lr_steps"] == 2 and records["NAF"]["value_lr_agreement"] == "different"
    assert records["NAF"]["exploration_scale_agreement"] == "exact"
    assert records["NAF"]["agreement"] == "different"
    assert records["Mine"]["algorithm"] is None and records["Mine"]["agreement"] is None
    rows = {row[1]: row for row in table.rows}
    assert rows["Actor-Expert"][3:6] == ["5e-3 ✓", "5e-2", "5e-2 ✓"]
    assert rows["QT-Opt"][4:6] == ["1e-1", "5e-2 ≈"]
    assert rows["NAF"][5] == "1e-3 ✗" and rows["NAF"][7] == "exploration scale (0.1) ✓"
    assert "runs=2" in table.title and "1 exact, 1 within one grid step, 1 further" in notes[0]
    assert [row[1] for row in table.rows].count("QT-Opt") == 1            # shown once, with a note
    assert "shown once: QT-Opt (Bimodal, cmp; also cmp-again)" in notes[1]
    assert "Soft Q-learning" in notes[2] and "QT-Opt" not in notes[2].split(": ", 1)[1]
    out = io.StringIO()
    render([table], "latex", out)
    assert r"$\checkmark$" in out.getvalue() and r"$\approx$" in out.getvalue()


# -- reading while workers write ---------------------------------------------------------------------
def test_reports_read_while_a_writer_holds_a_transaction(tmp_path):
    from aectl.db import begin_immediate

    path = tmp_path / "busy.db"
    build_study(f"sqlite:///{path}")
    writer = make_engine(f"sqlite:///{path}")
    reader = open_database(f"sqlite:///{path}")
    write_conn = writer.connect()
    try:
        begin_immediate(write_conn)
        transaction = write_conn.begin()
        write_conn.exec_driver_sql("UPDATE results SET score = 1e9")          # holds the write lock
        started = time.perf_counter()
        scores = setting_scores(load_study(reader, Selection(sweep="toy")))
        assert time.perf_counter() - started < 5.0                         # never waits for the writer
        assert scores["score"].max() < 10                                  # nor sees its uncommitted rows
        with reader.connect() as read_conn, read_conn.begin():             # a report's open snapshot...
            before = read_conn.exec_driver_sql("SELECT max(score) FROM results").scalar()
            started = time.perf_counter()
            transaction.commit()                                           # ...does not hold the writer up
            assert time.perf_counter() - started < 5.0
            assert read_conn.exec_driver_sql("SELECT max(score) FROM results").scalar() == before
            with pytest.raises(OperationalError, match="readonly"):       # and a report cannot write
                read_conn.exec_driver_sql("DELETE FROM results")
    finally:
        write_conn.close()
        writer.dispose()
    try:
        assert load_study(reader, Selection(sweep="toy")).runs["score"].min() == 1e9   # a fresh read sees it
    finally:
        reader.dispose()


def test_the_thesis_preset_serves_every_figure():
    from aectl.reports.catalogue import figures as figure_catalogue
    from aectl.sweeps import load_sweep

    thesis = load_sweep("thesis")
    held = {(e.env, e.label) for e in thesis.experiments}
    for spec in figure_catalogue().values():
        for series in spec.series:
            for env in spec.envs:
                assert any((env, label) in held for label in series.labels), (spec.id, env, series.labels)
    runs = {(e.env, e.runs) for e in thesis.experiments}
    assert {r for env, r in runs if env == "Bimodal"} == {30}
    assert {r for env, r in runs if env == "Ant"} == {10}
    labels = [e["label"] for e in thesis.document["experiments"]]     # stored in order, for the reports
    assert labels[0] == "Actor-Expert" and "Actor-Expert (uniform sampling)" in labels


def test_a_run_shorter_than_the_smoothing_window_still_draws_a_curve():
    import pandas as pd

    from aectl.reports.curves import learning_curve

    evaluations = pd.DataFrame({"job_id": [1, 1, 1, 2, 2, 2], "step": [0, 100, 200] * 2,
                                "mean": [-1200.0, -900.0, -600.0, -1000.0, -700.0, -400.0]})
    curve = learning_curve(evaluations, {1: 0, 2: 1}, window=10)
    # Three evaluations per run: the window shrinks to 2 so two smoothed points remain.
    assert curve.window == 2
    assert curve.steps.tolist() == [100, 200]
    assert curve.mean.tolist() == [(-1050.0 + -850.0) / 2, (-750.0 + -550.0) / 2]


def test_a_crowded_row_of_sensitivity_panels_labels_only_the_powers_of_ten():
    import pandas as pd

    from aectl.reports.selection import Variant

    grid = [1e-5, 5e-5, 1e-4, 5e-4, 1e-3]
    variant = Variant("s", "Bimodal", "SQL", "sql", ("actor_lr", "expert_lr", "reward_scale"), "SQL")
    rows = [{"env": "Bimodal", "panel": panel, "param": panel, "value": value, "sweep": "s",
             "label": "SQL", "score": 1.0, "se": 0.1}
            for panel, values in (("actor_lr", grid), ("expert_lr", grid), ("reward_scale", [1, 10, 100]))
            for value in values]

    def labels(sens):
        figure = sensitivity_figure(sens, [variant])
        return [[t.get_text() for t in ax.get_xticklabels()] for ax in figure.axes if ax.get_visible()]

    three = labels(pd.DataFrame(rows))
    assert three[0] == ["1e-5", "", "1e-4", "", "1e-3"]      # every tick kept, 5e-x unlabelled
    assert three[2] == ["1", "10", "100"]                      # all powers of ten: all labelled
    two = labels(pd.DataFrame([row for row in rows if row["panel"] != "reward_scale"]))
    assert two[0] == ["1e-5", "5e-5", "1e-4", "5e-4", "1e-3"]  # two panels a row have the room
