"""The study's figures from the catalogue: series found by config identity, what a figure lacks,
and what a drawn figure shows (labels, reference lines, line styles, colours, the smoothing).

Databases are planted with the configurations the presets plan (so their ids are the real ones)
and synthetic runs whose every number is known, through tests/test_reports.py's SyntheticDB.
"""

from __future__ import annotations

import json

import pytest

from aectl.reports import open_database
from aectl.reports.catalogue import draw_figure, figures as figure_catalogue
from aectl.reports.data import ReportError
from aectl.reports.figures import note_of
from aectl.reports.matching import match_series
from aectl.reports.styling import PALETTE, series_looks
from aectl.reports.uncertainty import parse_interval
from aectl.sweeps import load_sweep, plan_sweep
from test_reports import SyntheticDB, _curve

SMALL = {"runs": 2, "train_steps": 35, "grid_stride": 6}      # 2 values per swept list
EVAL_ACTION = ["Actor-Critic (sample action)", "Actor-Critic (mean action)",
               "Soft Actor-Critic (sample action)", "Soft Actor-Critic (mean action)"]


def plant(db: SyntheticDB, preset: str, name: str | None = None, *, source: str | None = None,
          scale: dict | None = None, labels: list[str] | None = None, rename: dict | None = None,
          missing_seed: str | None = None, evals: int = 8, settings: int | None = None) -> dict:
    """A sweep made as ``aectl sweep create PRESET`` at ``scale`` would make it, with finished runs.

    Every setting's runs are ``_curve(level, seed)``, the level rising with the setting's position
    in its label's grid (so the last setting of each label is its best). ``rename`` stores a label
    under another name; ``missing_seed`` leaves the last seed of that label's first setting unrun;
    ``settings`` keeps only the first so many settings of each label.
    Returns {(label, position): config_id}.
    """
    scale = dict(SMALL if scale is None else scale)
    plan = plan_sweep(load_sweep(preset), **scale)
    members = [m for m in plan.members if labels is None or m.label in labels]
    rename = rename or {}
    stored = list(dict.fromkeys(rename.get(m.label, m.label) for m in members))
    sweep = db.sweep(name or preset, stored, source=source or preset, scale=plan.scale)
    ids, position = {}, {}
    for member in members:
        label = rename.get(member.label, member.label)
        i = position[label] = position.get(label, -1) + 1
        if settings is not None and i >= settings:
            continue
        config = member.config
        if member.config_id not in db.params:
            db._config_row(config.agent, config.env, config.canonical_json(), config.params)
        db.member(sweep, member.config_id, label, runs=member.runs)
        ids[(label, i)] = member.config_id
        for seed in range(member.runs):
            if (member.config_id,
                seed) in db.curves or (label == missing_seed and i == 0 and seed == member.runs - 1):
                continue
            db.run(member.config_id, seed, _curve(0.5 + 0.1 * i + 0.05 * stored.index(label), seed, n=evals))
    return ids


@pytest.fixture
def url(tmp_path):
    return f"sqlite:///{tmp_path / 'figures.db'}"


def _draw(url, figure_id, **options):
    engine = open_database(url)
    try:
        return draw_figure(engine, figure_id, **options)
    finally:
        engine.dispose()


def _means(figure, ax=0):
    return {line.get_gid()[5:]: line for line in figure.axes[ax].lines
            if (line.get_gid() or "").startswith("mean:")}


def test_catalogue_names_every_figure_of_the_study():
    catalogue = figure_catalogue()
    assert list(catalogue) == ["6.1", "6.2", "6.3", "6.4", "6.5", "7.1", "7.2", "7.3", "7.4", "8.1", "8.2",
                               "9.1", "9.2", "9.3", "9.4", "9.5"]
    from aectl.sweeps import load_sweep, preset_names

    presets = set(preset_names())
    for spec in catalogue.values():
        for series in spec.series:
            assert set(series.presets) <= presets, (spec.id, series.presets)
            # every series exists, under one of its labels, in one of its presets for each of its panels
            for env in spec.envs:
                held = {(e.env, e.label) for p in series.presets for e in load_sweep(p).experiments}
                assert any((env, label) in held for label in series.labels), (spec.id, env, series.labels)
    assert catalogue["6.4"].params == ("value_lr",)
    # 9.3's sampled-action series are told apart by line style as a method evaluated two ways is
    assert all(series.style is None for series in catalogue["9.3"].series)



# -- which sweep serves a series -------------------------------------------------------------------
def test_a_figure_finds_its_series_in_any_sweep_holding_their_configs(url):
    db = SyntheticDB(url)
    # README's sweep: Actor-Expert and Actor-Expert+ of Figure 6.1, though made from another preset
    plant(db, "bimodal-ae-study", "readme-study")
    # a sweep *named* like 6.1's preset whose "QT-Opt" runs the unimodal QT-Opt's settings: by
    # identity it is the series "QT-Opt (unimodal)", and 6.1's "QT-Opt" stays missing
    plant(db, "bimodal-qlearning", labels=["QT-Opt (unimodal)"], rename={"QT-Opt (unimodal)": "QT-Opt"})
    # the same Actor-Expert configurations at another training length are another experiment
    plant(db, "bimodal-ae", "longer", scale={**SMALL, "train_steps": 40})
    db.engine.dispose()
    engine = open_database(url)
    try:
        spec = figure_catalogue()["6.1"]
        matches = match_series(engine, spec)
    finally:
        engine.dispose()
    names = [s.name for s in spec.series]
    found = {names[i]: (m.sweep, m.label, len(m.configs), m.expected) for (_, i), m in matches.found.items()}
    assert found == {"Actor-Expert": ("readme-study", "Actor-Expert", 4, 4),
                     "Actor-Expert+": ("readme-study", "Actor-Expert+", 4, 4),
                     "QT-Opt (unimodal)": ("bimodal-qlearning", "QT-Opt", 2, 2)}
    assert "QT-Opt" in [names[i] for _, i in matches.absent] and not matches.ambiguous
    drawn = _draw(url, "6.1", allow_partial=True)
    assert set(_means(drawn.figure)) == {"Actor-Expert", "Actor-Expert+", "QT-Opt (unimodal)"}
    # --sweep restricts the search: only the longer sweep's Actor-Expert is there to be drawn
    drawn = _draw(url, "6.1", sweeps=("longer",), allow_partial=True)
    assert set(_means(drawn.figure)) == {"Actor-Expert"} and "train_steps=40" in drawn.scale


@pytest.mark.parametrize("width, shown", [(None, ""), (4, "group_width=4"), (0, "")])
def test_a_sweep_serves_the_figures_at_its_own_group_width(url, width, shown):
    # None: the default width, stored in the scale and not printed; 0: runs alone, as a sweep made
    # before groups were the default (its scale names no width).
    db = SyntheticDB(url)
    plant(db, "bimodal-eval-action", "grouped", scale={**SMALL, "group_width": width})
    db.engine.dispose()
    drawn = _draw(url, "9.2")
    assert drawn.missing == [] and set(_means(drawn.figure)) == set(EVAL_ACTION)
    assert ("group_width" in drawn.scale) == bool(shown) and shown in drawn.scale
    assert ("group_width" in drawn.gaps.scale) == (width != 0)

    # A figure lacking series asks for them at the width of those it found.
    half = url.replace("figures.db", "half.db")
    db = SyntheticDB(half)
    plant(db, "bimodal-eval-action", "grouped", scale={**SMALL, "group_width": width}, labels=EVAL_ACTION[:2])
    db.engine.dispose()
    with pytest.raises(ReportError) as refused:
        _draw(half, "9.2")
    flag = "" if width is None else f" --group-width {width}"
    assert str(refused.value).endswith(f"--runs 2 --train-steps 35 --grid-stride 6{flag}")


def test_a_sweep_holding_more_settings_draws_only_the_series_own(url):
    db = SyntheticDB(url)
    ids = plant(db, "bimodal-ae", "wide", scale={**SMALL, "grid_stride": 3})     # 3 x 3 settings
    db.engine.dispose()
    drawn = _draw(url, "6.4", sweeps=("wide",), allow_partial=True)
    # at the sweep's own scale (stride 3) the series has those 9 settings: all held, the best drawn
    record = next(r for r in drawn.tables[0].records if r["label"] == "Actor-Expert")
    assert record["config_id"] in {ids[("Actor-Expert", i)] for i in range(6, 9)}
    assert not any("holds" in item for item in drawn.missing)


def test_two_sweeps_at_different_scales_tied_ask_for_sweep(url):
    db = SyntheticDB(url)
    plant(db, "bimodal-eval-action", "eval-a")
    plant(db, "bimodal-eval-action", "eval-b", scale={**SMALL, "train_steps": 40})
    db.engine.dispose()
    with pytest.raises(ReportError) as refused:
        _draw(url, "9.2")
    assert "held at different scales by sweeps eval-a, eval-b; choose with --sweep" in str(refused.value)
    assert _draw(url, "9.2", sweeps=("eval-b",)).missing == []


# -- what a figure lacks ----------------------------------------------------------------------------
def test_missing_series_say_which_in_one_line_and_the_command_that_creates_them(url, cli, tmp_path):
    db = SyntheticDB(url)
    plant(db, "bimodal-ae-study", "readme-study")
    db.engine.dispose()
    with pytest.raises(ReportError) as refused:
        _draw(url, "6.1")
    lines = str(refused.value).splitlines()
    absent = ("Actor-Expert (unimodal), Actor-Expert+ (unimodal), QT-Opt, QT-Opt (unimodal), Wire-fitting, "
              "NAF, PICNN, Soft Q-learning")
    assert lines == [f"figure 6.1: no sweep holds {absent} (8 of 10 series); draw what exists with "
                     "--allow-partial, "
                     "or create them:",
                     "  aectl sweep create bimodal-qlearning --runs 2 --train-steps 35 --grid-stride 6"]
    out = tmp_path / "f.png"
    result = cli("report", "figure", "6.1", "--db", url, "--out", str(out))
    assert result.exit_code == 2 and not out.exists() and "Traceback" not in result.output
    assert result.stderr.splitlines() == [f"aectl: error: {lines[0]}", lines[1]]
    # --allow-partial draws the two series there are and warns with the same lines, once
    result = cli("report", "figure", "6.1", "--db", url, "--out", str(out), "--allow-partial")
    assert result.exit_code == 0, result.output
    warning = [line for line in result.stderr.splitlines() if "aectl: warning:" in line]
    assert warning == [f"aectl: warning: figure 6.1 is partial: no sweep holds {absent} (8 of 10 series); "
                       "create them:"]
    assert "  aectl sweep create bimodal-qlearning --runs 2 --train-steps 35 --grid-stride 6" in result.stderr
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_the_command_for_a_missing_preset_picks_a_free_name(url):
    db = SyntheticDB(url)
    plant(db, "bimodal-ae", "bimodal-eval-action", source="bimodal-ae")    # the preset's name is taken
    db.engine.dispose()
    with pytest.raises(ReportError) as refused:
        _draw(url, "9.2")
    assert str(refused.value).splitlines()[1:] == [
        "  aectl sweep create bimodal-eval-action --runs 2 --train-steps 35 --grid-stride 6 --name "
        "bimodal-eval-action-2"]


def test_unfinished_and_thin_series_are_one_line_each(url):
    db = SyntheticDB(url)
    plant(db, "bimodal-eval-action", "eval-small", missing_seed="Actor-Critic (sample action)",
          labels=EVAL_ACTION[:3])
    plant(db, "bimodal-eval-action", "eval-thin", labels=EVAL_ACTION[3:], settings=1)
    db.engine.dispose()
    with pytest.raises(ReportError) as refused:
        _draw(url, "9.2")
    assert str(refused.value).splitlines() == [
        "figure 9.2: 1 series lacks settings; 1 series has unfinished runs (aectl worker runs them); "
        "draw what exists with --allow-partial, or create them:",
        "  aectl sweep create bimodal-eval-action --runs 2 --train-steps 35 --grid-stride 6",
        "  Soft Actor-Critic (mean action) (Bimodal, sweep eval-thin): holds 1 of its 4 settings",
        "  Actor-Critic (sample action) (Bimodal, sweep eval-small): 1 of 4 settings have fewer finished "
        "runs than the 2 asked for (fewest: 1)"]
    drawn = _draw(url, "9.2", allow_partial=True)
    assert len(_means(drawn.figure)) == 4 and "partial" in drawn.figure.get_suptitle()


# -- several sweeps, warnings once ----------------------------------------------------------------
def test_reports_take_several_sweeps_and_warn_once_per_variant(url, cli, tmp_path):
    db = SyntheticDB(url)
    plant(db, "bimodal-ae", "first")
    plant(db, "bimodal-ae-plus", "second", missing_seed="Actor-Expert+")
    third = db.sweep("third", ["Idle", "Empty"], source="bimodal-ae")
    db.member(third, next(iter(db.params)), "Idle", runs=5)        # seeds 2..4 never ran
    db.member(third, db.config("ae", "Bimodal", {"actor_lr": 0.5}), "Empty", runs=2)   # no run at all
    db.engine.dispose()
    result = cli("best-params", "--db", url, "--sweep", "first", "--sweep", "second", "--format", "json")
    assert result.exit_code == 0, result.output
    assert {(r["sweep"], r["label"]) for r in json.loads(result.stdout)} == {("first", "Actor-Expert"),
                                                                           ("second", "Actor-Expert+")}
    result = cli("report", "sensitivity", "--db", url, "--sweep", "first", "--sweep", "second",
                 "--sweep", "third", "--param", "expert_lr", "--format", "csv",
                 "--out", str(tmp_path / "s.png"))
    assert result.exit_code == 0, result.output
    warnings = [line for line in result.stderr.splitlines() if line.startswith("aectl: warning:")]
    assert len(warnings) == 3, "\n".join(warnings)
    for name in ("Actor-Expert+ (Bimodal, sweep second)", "Idle (Bimodal, sweep third)",
                 "Empty (Bimodal, sweep third)"):
        assert sum(name in w for w in warnings) == 1, (name, warnings)
    assert "Empty (Bimodal, sweep third) has no finished runs yet; left out" in warnings[-1]
    result = cli("report", "curves", "--db", url, "--sweep", "first", "--sweep", "nope", "--out",
                 str(tmp_path / "c.png"))
    assert result.exit_code == 2
    assert result.stderr.strip() == "aectl: error: no sweep named 'nope'; known: first, second, third"


# -- what a drawn figure shows --------------------------------------------------------------------
def test_a_method_evaluated_two_ways_keeps_its_colour_solid_for_sample_dashed_for_mean(url):
    db = SyntheticDB(url)
    plant(db, "bimodal-eval-action", "eval-small")
    db.engine.dispose()
    drawn = _draw(url, "9.2")
    means = _means(drawn.figure)
    assert list(means) == EVAL_ACTION
    ac_sample, ac_mean, sac_sample, sac_mean = (means[label] for label in EVAL_ACTION)
    assert ac_sample.get_color() == ac_mean.get_color() != sac_sample.get_color() == sac_mean.get_color()
    assert [line.get_linestyle() for line in means.values()] == ["-", "--", "-", "--"]
    assert ac_sample.get_marker() == ac_mean.get_marker() != sac_sample.get_marker()
    ax = drawn.figure.axes[0]
    references = {line.get_gid(): line.get_ydata()[0] for line in ax.lines
                  if (line.get_gid() or "").startswith("reference:")}
    assert references == {"reference:1.5": 1.5, "reference:1.0": 1.0}
    texts = [t.get_text() for t in ax.texts]
    assert "optimal action (1.5)" in texts and "sub-optimal action (1.0)" in texts
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("Training steps", "Evaluation return")
    # one panel: a paper column wide; the legend sits outside the panel, above it
    assert drawn.figure.get_size_inches()[0] == 3.5
    assert ax.get_legend() is None and len(drawn.figure.legends) == 1
    note = note_of(drawn.figure)
    assert "shaded: ± 1 standard error over runs" in note and "Smoothing: none." in note


def test_small_multiples_name_the_reference_lines_in_their_note_not_over_a_curve(url):
    db = SyntheticDB(url)
    plant(db, "bimodal-qlearning", settings=1)
    db.engine.dispose()
    drawn = _draw(url, "6.1", allow_partial=True)
    panels = [ax for ax in drawn.figure.axes if ax.get_visible()]
    assert len(panels) == 10
    for ax in panels:
        assert {line.get_gid() for line in ax.lines} >= {"reference:1.5", "reference:1.0"}
        assert len(ax.texts) == 0
    assert note_of(drawn.figure).endswith("Dotted lines: optimal action (1.5), sub-optimal action (1.0).")


def test_nine_series_differ_in_colour_marker_and_line_style():
    names = [f"Method {i}" for i in range(9)]
    looks = series_looks(names)
    assert len({look.color for look in looks.values()}) == 9
    assert {look.color for look in looks.values()} <= set(PALETTE)
    assert len({look.marker for look in looks.values()}) == 9
    assert len({look.linestyle for look in looks.values()}) == 4
    # a catalogue style wins; a method evaluated two ways makes every other series solid
    looks = series_looks(["A", "B (sample action)", "B (mean action)", "C"], {"C": ":"})
    assert [look.linestyle for look in looks.values()] == ["-", "-", "--", ":"]


def test_sensitivity_figure_words_references_and_bootstrap_note(url):
    db = SyntheticDB(url)
    plant(db, "bimodal-expert-lr", labels=["Actor-Expert", "QT-Opt", "NAF"])
    db.engine.dispose()
    drawn = _draw(url, "6.4", allow_partial=True, interval=parse_interval("bootstrap:0.95", 200, 0))
    ax = drawn.figure.axes[0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("Expert learning rate", "Mean return over evaluations")
    assert ax.get_xscale() == "log"
    assert {line.get_gid() for line in ax.lines if (line.get_gid() or "").startswith("reference:")} == \
        {"reference:1.5", "reference:1.0"}
    note = note_of(drawn.figure)
    assert "Bars: 95% bootstrap CI of the mean over runs (200 resamples)." in note
    scores = [line for line in ax.lines if (line.get_gid() or "").startswith("score:")]
    assert len({line.get_color() for line in scores}) == len({line.get_marker() for line in scores}) == 3


def test_the_smoothing_window_is_the_same_in_panel_note_and_table(url):
    db = SyntheticDB(url)
    # six evaluations per run: the window of 10 shrinks to 5, and every place says 5
    plant(db, "pendulum-qlearning", labels=["Actor-Expert", "NAF"], evals=6)
    db.engine.dispose()
    drawn = _draw(url, "7.1", allow_partial=True)
    ax = drawn.figure.axes[0]
    assert ax.get_title() == "Pendulum, moving average of 5"
    assert "a trailing moving average of 5 evaluations per run" in note_of(drawn.figure)
    table = drawn.tables[0]
    assert {row[table.columns.index("Smoothing")] for row in table.rows} == {"moving average of 5"}
    assert {record["window"] for record in table.records} == {5}
    assert "Bimodal" not in drawn.figure.get_suptitle()
    assert not [line for line in ax.lines if "reference" in (line.get_gid() or "")]


def test_four_panels_fill_two_columns(url):
    db = SyntheticDB(url)
    plant(db, "pendulum-uniform-sampling")
    plant(db, "mujoco-uniform-sampling")
    db.engine.dispose()
    drawn = _draw(url, "9.5")
    shown = [ax for ax in drawn.figure.axes if ax.get_visible()]
    assert [ax.get_title().split(" ")[0] for ax in shown] == ["Pendulum", "HalfCheetah", "Hopper", "Ant"]
    assert drawn.figure.get_size_inches()[0] == 7.0
    colours = [{line.get_gid(): line.get_color() for line in ax.lines if line.get_gid().startswith("mean:")}
               for ax in shown]
    assert all(c == colours[0] for c in colours) and len(set(colours[0].values())) == 2


def test_a_series_keeps_its_look_whichever_others_are_missing(url):
    db = SyntheticDB(url)
    plant(db, "bimodal-qlearning", labels=["Actor-Expert", "NAF"])
    db.engine.dispose()
    partial = _means(_draw(url, "6.1", allow_partial=True).figure)
    db = SyntheticDB(url)
    plant(db, "bimodal-qlearning", "more", labels=["QT-Opt"])
    db.engine.dispose()
    fuller = _means(_draw(url, "6.1", allow_partial=True).figure)
    for name in ("Actor-Expert", "NAF"):
        assert (partial[name].get_color(), partial[name].get_marker(), partial[name].get_linestyle()) == \
            (fuller[name].get_color(), fuller[name].get_marker(), fuller[name].get_linestyle())
    assert partial["NAF"].get_color() == PALETTE[7]          # 6.1's eighth series, with or without the rest


def test_long_step_axes_are_labelled_in_thousands_and_short_ones_as_numbers():
    from matplotlib.figure import Figure

    from aectl.reports.figures import _step_ticks
    labels = {}
    for last in (10_000, 200_000):
        ax = Figure().subplots()
        ax.plot([0, last], [0, 1])
        _step_ticks(ax, last)
        ax.figure.canvas.draw()
        labels[last] = [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
    assert "200k" in labels[200_000] and all(label.endswith("k") for label in labels[200_000])
    assert len(labels[200_000]) <= 7
    assert not any(label.endswith("k") for label in labels[10_000])
