"""The paper-scale study's machinery (studies/): resumable parts, the summary, the
analysis, and the notebook on the committed summary."""

import json
import math
import os
import pathlib
import sys
import time

import numpy as np
import pytest

STUDIES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "studies")
sys.path.insert(0, STUDIES)

import analysis  # noqa: E402
import layout  # noqa: E402
import peaks  # noqa: E402
import verdicts  # noqa: E402
import run  # noqa: E402
import summarise  # noqa: E402

import jshear  # noqa: E402
from conftest import DEM_SCENE  # noqa: E402


def _tiny_parts():
    return {"dem_t": ("dem", dict(DEM_SCENE, seeds=2, vw=[0.3, 1.0], duration=3.0,
                                  sample_every=0.1, n_blocks=3), 1.0),
            "meso_t": ("meso", dict(delta=[0.1, 0.5], seeds=2, L=20, steps=600, burn_in=100,
                                    n_blocks=2), 0.0)}


@pytest.fixture
def tiny_study(tmp_path, monkeypatch):
    monkeypatch.setattr(layout, "parts", _tiny_parts)
    monkeypatch.setattr(layout, "DATA", str(tmp_path / "data"))
    monkeypatch.setattr(layout, "COSTS", str(tmp_path / "costs.jsonl"))
    monkeypatch.setattr(layout, "SUMMARY", str(tmp_path / "summary.json"))
    monkeypatch.setattr(layout, "UNITS", str(tmp_path / "units.json"))
    monkeypatch.setattr(layout, "KEPT", str(tmp_path / "kept"))
    monkeypatch.setattr(summarise, "MIN_KEPT", 1.0)  # the tiny parts keep 2 time units
    os.makedirs(layout.DATA)
    return tmp_path


def test_parts_resume_restore_and_summarise(tiny_study):
    path = os.path.join(layout.DATA, "dem_t.h5")
    # One chunk (the deadline passes during it); the next call goes on to the end. No
    # copy of the file is kept: a sweep file survives a kill (tests/test_crash_safety.py).
    assert not run.run_part("dem_t", time.time() + 1e-3)
    assert run.readable(path) and not os.path.exists(path + ".bak")
    assert run.run_part("dem_t", time.time() + 600)
    assert run.run_part("meso_t", time.time() + 600)
    whole = jshear.sweep("dem", progress=False, **_tiny_parts()["dem_t"][1])
    resumed = jshear.load(path)
    for name in ("stress", "ekin", "velocity_profile"):
        np.testing.assert_array_equal(resumed.data[name], whole.data[name])
    rows = [json.loads(line) for line in open(layout.COSTS)]
    assert [r["part"] for r in rows].count("dem_t") == 3  # one row per chunk
    summary = summarise.load()
    entry = summary["dem_t"]
    assert entry["complete"] and entry["t_recorded"] == pytest.approx(whole.n_recorded * whole.time_per_record)
    np.testing.assert_allclose(entry["means"]["stress"]["mean"],
                               whole.mean("stress", 1.0), rtol=1e-5)
    # Slip next to the walls from the same profile, and a ratio per v_w.
    prof = whole.stats("velocity_profile", 1.0)["mean"]
    np.testing.assert_allclose(entry["wall_slip"]["bottom"], 1 - prof[:, 0] / [0.3, 1.0],
                               rtol=1e-4, atol=1e-6)
    assert summary["meso_t"]["complete"] and len(summary["meso_t"]["avalanches"]) == 2
    # The transients' log windows cover every record once.
    edges = entry["transients"]["edges"]
    assert edges[0] == 0 and edges[-1] == whole.n_recorded and np.all(np.diff(edges) > 0)
    analysis.MESO_OF["dem_t"] = "meso_t"
    rows = dict(analysis.claims(summary, "dem_t"))
    assert "n_sb maximum (paper: v_w = 0.3)" in rows


@pytest.mark.heavy
def test_a_unit_goes_on_from_a_finished_shorter_one(tiny_study, monkeypatch, capsys):
    """A part of EXTENDS starts from the base part's finished unit of the same v_w where
    its file is at hand (the runner's first chunk extends it), and runs from the start
    where not: the same records either way, as one longer sweep's."""
    parts = dict(_tiny_parts())
    parts["dem_tlong"] = ("dem", dict(parts["dem_t"][1], vw=[1.0], duration=6.0,
                                      n_blocks=6), 1.0)
    monkeypatch.setattr(layout, "SPLIT", ("dem_t", "dem_tlong"))
    monkeypatch.setattr(layout, "PACKINGS_OF", {"dem_tlong": "dem_t"})
    monkeypatch.setattr(layout, "EXTENDS", {"dem_tlong": "dem_t"})
    monkeypatch.setattr(layout, "parts", lambda: layout.with_units(parts))
    for name in ("dem_t/packings", "dem_t/vw1", "dem_tlong/vw1"):
        assert run.run_part(name, time.time() + 600)
    assert "dem_tlong/vw1: goes on from dem_t_vw1.h5" in capsys.readouterr().out
    extended = jshear.load(layout.path_of("dem_tlong/vw1"))
    assert [(e["extended_from"], e["extended_to"]) for e in extended.extensions] == [(3.0, 6.0)]
    os.remove(layout.path_of("dem_t/vw1"))
    os.rename(layout.path_of("dem_tlong/vw1"), str(tiny_study / "extended.h5"))
    assert run.run_part("dem_tlong/vw1", time.time() + 600)
    direct = jshear.load(layout.path_of("dem_tlong/vw1"))
    assert direct.extensions == ()
    for name in ("stress", "ekin", "n_sb", "velocity_profile"):
        np.testing.assert_array_equal(extended.data[name], direct.data[name], err_msg=name)


@pytest.mark.heavy
def test_a_split_part_joins_into_the_whole_sweeps_summary(tiny_study, monkeypatch):
    # dem_t run as its packings and one sweep per v_w, joined: the summary of the one
    # sweep of both v_w from those packings, row for row, and costs from its units.
    monkeypatch.setattr(layout, "SPLIT", ("dem_t",))
    monkeypatch.setattr(layout, "parts", lambda: layout.with_units(_tiny_parts()))
    names = run.groups()["dem_t"]
    assert names == ["dem_t/packings", "dem_t/vw0.3", "dem_t/vw1"]
    assert run.expand(["dem_t"]) == names
    for name in names[:2]:
        assert run.run_part(name, time.time() + 600)
    half = summarise.load()["dem_t"]
    assert half["vw"] == [0.3] and not half["complete"] and half["units_done"] == 1
    assert run.run_part(names[2], time.time() + 600)
    # The group leaves out units finished in units.json; a unit named runs again.
    assert run.expand(["dem_t"]) == names[:1]
    assert run.expand(["dem_t/vw1", "dem_t"]) == names[2:] + names[:1]
    n_rows = len(open(layout.COSTS).readlines())
    assert run.run_part(names[0], time.time() + 600)   # prepared once: not run again
    # A later sitting (the data folder gone) takes the packings kept in git.
    os.remove(layout.path_of(names[0]))
    assert run.run_part(names[0], time.time() + 600)
    assert run.finished(layout.path_of(names[0]))
    assert len(open(layout.COSTS).readlines()) == n_rows
    # and shears them as the sitting that prepared them did.
    first = jshear.load(layout.path_of(names[2]))
    os.rename(layout.path_of(names[2]), layout.path_of(names[2]) + ".first")
    assert run.run_part(names[2], time.time() + 600)
    np.testing.assert_array_equal(jshear.load(layout.path_of(names[2])).data["stress"],
                                  first.data["stress"])
    n_rows = len(open(layout.COSTS).readlines())
    # A unit whose chunks so far say it would not finish by the deadline is not started.
    os.rename(layout.path_of(names[1]), layout.path_of(names[1]) + ".done")
    assert run.run_part(names[1], time.time() + 1e-3) is None
    assert not os.path.exists(layout.path_of(names[1]))
    assert len(open(layout.COSTS).readlines()) == n_rows
    joined = summarise.load()["dem_t"]
    kw = dict(_tiny_parts()["dem_t"][1], packings=layout.path_of("dem_t/packings"))
    whole = summarise.dem_summary(jshear.sweep("dem", progress=False, **kw), 1.0)
    assert joined["complete"] and joined["units_done"] == joined["units"] == 2
    rows = [k for k in summarise.ROW_KEYS if k in whole]   # a part's own (no ekin_split here)
    assert rows == [k for k in summarise.ROW_KEYS if k in joined]
    for key in rows + ["transients", "t_kept", "t_recorded", "seeds"]:
        assert joined[key] == whole[key], key
    units = summarise.load(layout.UNITS)
    assert sorted(units) == ["dem_t/vw0.3", "dem_t/vw1"]
    last = {}
    for line in open(layout.COSTS):
        row = json.loads(line)
        last[row["part"]] = row   # each sweep's timing is cumulative: its last row's
    timing = joined["cost"]["timing"]
    assert timing["shear_particle_steps"] == sum(
        last[n]["timing"]["shear_particle_steps"] for n in names)
    assert timing["prepare_particle_steps"] == last[names[0]]["timing"]["prepare_particle_steps"] > 0


def test_log_windows_cover_the_records_once():
    for n in (1, 7, 100, 15000):
        edges = summarise.log_windows(n)
        assert edges[0] == 0 and edges[-1] == n and np.all(np.diff(edges) >= 1)
        assert len(edges) - 1 <= summarise.TRANSIENT_POINTS


def test_coarse_transient_is_the_record_weighted_mean():
    rng = np.random.default_rng(0)
    n = 2000
    x = rng.random((2, 3, n))
    edges = summarise.log_windows(n)
    w = np.stack([x[..., a:b].mean(-1) for a, b in zip(edges[:-1], edges[1:])], -1)
    t = 0.1 * (np.arange(n) + 1)
    tw = [t[a:b].mean() for a, b in zip(edges[:-1], edges[1:])]
    entry = dict(transients=dict(edges=edges.tolist(), time=tw, ekin=w.tolist()))
    ct, cv = analysis.coarse_transient(entry, "ekin", per_decade=1)
    # 1 per decade: windows of t in [0.1, 1), [1, 10), [10, 100), [100, 1000).
    for k, (lo, hi) in enumerate([(0.1, 1), (1, 10), (10, 100), (100, 1000)]):
        sel = (t >= lo * (1 - 1e-12)) & (t < hi)
        # A log window straddling a decade boundary goes to one side: compare loosely
        # where that happens, exactly inside.
        np.testing.assert_allclose(cv[..., k], x[..., sel].mean(-1), atol=0.05)
    assert np.all(np.diff(ct) > 0)


def test_extremum_and_slope():
    values = np.array([1.0, 1.5, 2.5, 1.2, 0.9])
    best, share, inner = analysis.extremum(values, np.full(5, 0.05), "max")
    assert best == 2 and share > 0.99 and inner
    best, share, inner = analysis.extremum(values, np.full(5, 2.0), "max")
    assert not inner  # errors larger than the bump
    x = np.array([1.0, 3.0, 10.0])
    slope, err = analysis.log_slope(x, 5 * x**-0.5, 0.01 * 5 * x**-0.5)
    assert slope == pytest.approx(-0.5) and 0 < err < 0.05
    hist = dict(s=[1.0, 2.0, 4.0, 8.0], p=[0.5, 0.2, 0.05, 0.01], counts=[50, 30, 15, 5])
    assert analysis.size_quantile(hist, 0.5) == 1.0
    assert analysis.size_quantile(hist, 0.9) == 4.0


def _row(x, p):
    """Row p of an entry's per-v_w leaves, as a one-row entry's."""
    return {k: _row(v, p) for k, v in x.items()} if isinstance(x, dict) else [x[p]]


def _units_of(entry: dict, part: str) -> dict:
    """A finished part's entry cut into the one-v_w entries its units would have."""
    units = {}
    for p, v in enumerate(entry["vw"]):
        unit = {k: (_row(x, p) if k in summarise.ROW_KEYS else x) for k, x in entry.items()}
        unit["transients"] = dict(entry["transients"], **{
            k: [entry["transients"][k][p]] for k in ("ekin", "stress")})
        units[layout.unit_name(part, v)] = unit
    return units


def test_rejoin_rebuilds_a_split_part_from_units_json_alone(tmp_path, monkeypatch):
    whole = analysis.load()["dem20"]
    monkeypatch.setattr(layout, "SPLIT", ("dem20",))
    monkeypatch.setattr(layout, "UNITS", str(tmp_path / "units.json"))
    monkeypatch.setattr(layout, "SUMMARY", str(tmp_path / "summary.json"))
    monkeypatch.setattr(layout, "COSTS", str(tmp_path / "costs.jsonl"))
    units = _units_of(whole, "dem20")
    summarise.save(layout.UNITS, dict(list(units.items())[:3]))
    summarise.save(layout.SUMMARY, {"other": {"kept": 1}})
    summarise.main(["--rejoin"])
    summary = summarise.load()
    assert summary["other"] == {"kept": 1}
    assert summary["dem20"]["units_done"] == 3 and summary["dem20"]["vw"] == whole["vw"][:3]
    summarise.save(layout.UNITS, units)
    assert summarise.rejoin(["dem20"]) == ["dem20"]
    assert summarise.load()["dem20"]["means"] == whole["means"]


@pytest.mark.heavy
def test_join_restores_the_entry_it_was_cut_from_and_the_notebook_runs_on_a_part(
        tmp_path, monkeypatch):
    # The finished lx = 20 part, cut into units and joined back: the same rows. Joined
    # from 3 of its 8 units (a part still being run), the notebook still runs.
    summary = summarise.load()
    whole = summary["dem20"]
    monkeypatch.setattr(layout, "SPLIT", ("dem20",))
    units = _units_of(whole, "dem20")
    joined = summarise.join("dem20", units)
    rows = [k for k in summarise.ROW_KEYS if k in whole]
    assert rows == [k for k in summarise.ROW_KEYS if k in joined]
    for key in rows + ["transients", "t_recorded", "params", "seeds"]:
        assert joined[key] == whole[key], key
    assert joined["complete"] and joined["t_kept"] == whole["t_kept"]
    some = {k: units[k] for k in list(units)[2:5]}
    part = summarise.join("dem20", some)
    assert part["vw"] == whole["vw"][2:5] and not part["complete"]
    assert part["units_done"] == 3 and part["units"] == 8
    summary["dem40"] = dict(part, cost=whole["cost"])
    path = tmp_path / "summary.json"
    path.write_text(json.dumps(summary))
    monkeypatch.setenv("JSHEAR_STUDY_SUMMARY", str(path))
    text = " ".join(str(o.get("text", "")) for o in _execute_notebook()[0])
    assert "3 of 8 v_w finished" in text
    rows = dict(analysis.claims(summary, "dem40"))
    assert rows["v_w finished (a part run one v_w at a time)"].startswith("0.2, 0.3, 0.5: 3 of 8")


VALUES_MARK = "jshear-notebook-values "


def _execute_notebook(name="paper_scale.ipynb", values=None):
    """The notebook executed on the summary (JSHEAR_STUDY_SUMMARY's, else the committed
    one): its outputs, and the JSON of `values`, an expression of the notebook's own
    variables evaluated after its last cell (None: nothing). Every cell whose committed
    outputs hold a figure draws one again."""
    import nbformat
    from nbclient import NotebookClient
    path = os.path.join(STUDIES, name)
    nb = nbformat.read(path, as_version=4)
    stored = [c.get("outputs", []) for c in nb.cells]
    if values is not None:
        nb.cells.append(nbformat.v4.new_code_cell(
            "import json as _json\n" f"print({VALUES_MARK!r} + _json.dumps({values}, "
            "default=lambda x: np.asarray(x).tolist()))"))
    NotebookClient(nb, timeout=300, kernel_name="python3",
                   resources={"metadata": {"path": STUDIES}}).execute()
    pngs = lambda outputs: sum("image/png" in o.get("data", {}) for o in outputs)
    plotting = [i for i, outputs in enumerate(stored) if pngs(outputs)]
    assert plotting, name
    assert [i for i in plotting if not pngs(nb.cells[i].get("outputs", []))] == []
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    if values is None:
        return outputs, None
    text = "".join(o.get("text", "") for o in nb.cells[-1].outputs)
    return outputs, json.loads(text[text.index(VALUES_MARK) + len(VALUES_MARK):])


def _as_quoted(got, quoted, decimals):
    """`got` is the text's `quoted` numbers to their last quoted digit (one unit of it)."""
    got, quoted = np.asarray(got, float), np.asarray(quoted, float)
    unit = 10.0 ** -np.asarray(decimals, float)
    assert got.shape == quoted.shape and np.all(np.abs(got - quoted) <= 1.01 * unit), (got, quoted)


@pytest.mark.heavy
def test_notebook_runs_on_the_committed_summary():
    _, v = _execute_notebook(values=(
        'dict(vw40=S["dem40"]["vw"], vw20=S["dem20"]["vw"], '
        'n_sb40=A.mean_sem(S["dem40"], "n_sb"), stress40=A.mean_sem(S["dem40"], "stress"), '
        'n_sb20=A.mean_sem(S["dem20"], "n_sb"), stress20=A.mean_sem(S["dem20"], "stress"))'))
    vw = np.asarray(v["vw40"])
    assert v["vw20"] == v["vw40"] == [0.03, 0.1, 0.2, 0.3, 0.5, 1.0, 3.0, 10.0]
    (n40, n40_err), (s40, s40_err) = np.asarray(v["n_sb40"]), np.asarray(v["stress40"])
    (n20, _), (s20, _) = np.asarray(v["n_sb20"]), np.asarray(v["stress20"])
    # "At lx = 40": the n_sb and stress at every v_w, with their errors.
    _as_quoted(n40, [1.94, 1.58, 2.52, 2.64, 2.64, 2.39, 2.56, 2.01], 2)
    _as_quoted(n40_err, [0.11, 0.09, 0.06, 0.03, 0.05, 0.04, 0.10, 0.01], 2)
    _as_quoted(s40, [0.2485, 0.2414, 0.2410, 0.2494, 0.2572, 0.2729, 0.327, 0.448],
               [4, 4, 4, 4, 4, 4, 3, 3])
    _as_quoted(s40_err, [0.0017, 0.0028, 0.0012, 0.0009, 0.0012, 0.0010, 0.002, 0.002],
               [4, 4, 4, 4, 4, 4, 3, 3])
    _as_quoted(s20[3:], [0.251, 0.262, 0.291, 0.375, 0.478], 3)  # "lx = 20: ..."
    # n_sb > 1 at every v_w at both sizes; the maximum at 0.3-0.5 (lx = 40), at 1 with
    # 2.33 (lx = 20); the stress's minimum inside the range at 0.1-0.2 (lx = 40).
    assert np.all(n40 > 1) and np.all(n20 > 1)
    assert vw[np.argmax(n40)] in (0.3, 0.5) and vw[np.argmax(n20)] == 1.0
    _as_quoted(n20.max(), 2.33, 2)
    assert vw[np.argmin(s40)] in (0.1, 0.2)


def test_open_questions_notebook_runs_on_the_committed_summary():
    outputs, v = _execute_notebook("open_questions.ipynb", values=(
        'dict(fig6=[(r["vw"], *r["total"]) for r in O.fig6_rows(S, "long20")], '
        'sizes=[(r["H"], r["vw"][np.argmax(r["n_sb"][0])], r["n_sb"][0].max(), '
        'r["n_sb"][1][np.argmax(r["n_sb"][0])]) for r in O.size_rows(S)])'))
    text = " ".join(str(o.get("text", "")) + str(o.get("data", {}).get("text/markdown", ""))
                    for o in outputs)
    assert "| question | what the runs say |" in text
    # "E_kin/v_w² is 57.7 ± 1.0, 65.2 ± 0.3 and 33.7 ± 0.4 at v_w = 1, 3 and 10" (lx = 20).
    fig6 = np.asarray(v["fig6"])
    assert fig6[:, 0].tolist() == [1.0, 3.0, 10.0]
    _as_quoted(fig6[:, 1:], [[57.7, 1.0], [65.2, 0.3], [33.7, 0.4]], 1)
    # The n_sb maximum "1.82 ± 0.02, 2.33 ± 0.03, 2.96 ± 0.06 and 4.68 ± 0.04 at H ≈ 22,
    # 42, 80 and 157" (each within its quoted error), H ≈ 157's at v_w = 1.
    H, at, top, err = np.asarray(v["sizes"]).T
    assert np.round(H).tolist() == [22, 42, 80, 157]
    quoted = np.array([1.82, 2.33, 2.96, 4.68])
    assert np.all(np.abs(top - quoted) <= np.array([0.02, 0.03, 0.06, 0.04])), top
    assert at[-1] == 1.0 and abs(top[-1] - 4.68) < 0.01 and abs(err[-1] - 0.04) < 0.01


def test_summary_is_small():
    assert os.path.getsize(os.path.join(STUDIES, "summary.json")) < 5e6


def test_settling_finds_each_transient_and_flags_a_drift():
    from types import SimpleNamespace
    rng = np.random.default_rng(1)
    t = 0.1 * np.arange(1, 10001)                              # 1000 time units
    steady = np.ones((4, t.size))
    approach = 1 + 2 * np.exp(-t / 100.0)                      # within 5 % after ~370
    drift = 1 + t / 1000.0                                      # never settles
    noise = 0.5 * rng.standard_normal((3, 4, t.size))  # block means ~0.03 (4 seeds)
    ekin = np.stack([approach * steady, steady, drift * steady]) + noise
    res = SimpleNamespace(data=dict(time=t, ekin=ekin, stress=np.ones_like(ekin)),
                          n_recorded=t.size, param_values=np.array([0.1, 1.0, 10.0]))
    discards, settled = summarise.settling(res, 200.0)
    assert 250 <= discards[0] <= 475 and settled[0]  # 2 e^(-t/100) ~ the noise
    assert discards[1] == 200.0 and settled[1]
    assert not settled[2]


def test_the_study_modules_import_no_cycle():
    """studies/: run.py and summarise.py share layout.py, and no module imports one that
    (directly or not, at any depth) imports it back."""
    from helpers import find_cycle, import_graph
    imports = import_graph(pathlib.Path(STUDIES))
    assert {"run", "summarise", "layout", "analysis"} <= set(imports)
    assert find_cycle(imports) is None, find_cycle(imports)
    assert "layout" in imports["summarise"] and "run" not in imports["summarise"]
    assert "summarise" in imports["run"]  # the reader sees real edges (a function's import)


def test_open_parts_share_packings_split_ekin_and_plan(tiny_study, monkeypatch):
    # A size-series part (its own packings, units planned with jshear.plan) and a long
    # part that shears the first's packings and keeps profile_count: run as a user
    # runs them, then E_kin's split against a numpy binning of the frames.
    from jshear import dem
    kw = dict(DEM_SCENE, seeds=2, n_blocks=4)
    dt = dem.program(vw=[1.0], seeds=1, **DEM_SCENE).config["dt"]
    kw = dict(kw, sample_every=0.1, duration=3.0)
    parts = {"size_t": ("dem", dict(kw, vw=[0.3, 1.0]), 1.0),
             "long_t": ("dem", dict(kw, vw=[1.0], **layout.LONG_RECORDS), 1.0)}
    monkeypatch.setattr(layout, "SPLIT", ("size_t", "long_t"))
    monkeypatch.setattr(layout, "PACKINGS_OF", {"long_t": "size_t"})
    monkeypatch.setattr(layout, "SIZES", {"size_t": {}})
    monkeypatch.setattr(layout, "parts", lambda: layout.with_units(parts))
    assert "long_t/packings" not in layout.parts()
    names = run.groups()["long_t"]
    assert names == ["size_t/packings", "long_t/vw1"]
    for name in run.expand(["size_t", "long_t"]):
        assert run.run_part(name, time.time() + 600)
    summary = summarise.load()
    size = summary["size_t"]
    assert size["complete"] and len(size["plan"]["n_sb"]) == 2 and "ekin_split" not in size
    res = jshear.load(layout.path_of("size_t/vw1"))
    plan = jshear.plan(res, "stress", target_sem=summarise.PLAN_TARGETS["stress"], discard=1.0)
    assert size["plan"]["stress"][1]["duration"] == plan["duration"]
    split = summary["long_t"]["ekin_split"]
    total = np.array(split["total"]["mean"])
    parts_sum = sum(np.array(split[k]["mean"]) for k in ("flow", "profile", "grains"))
    np.testing.assert_allclose(parts_sum, total, rtol=1e-5)
    # A record every step, one kept (the last, at the frame): its flow part is
    # 1/2 m_mean sum_b (sum of v_x in b)^2 / N_b, binned here from the frame's positions.
    names = ["ekin", "velocity_profile", "profile_count"]
    path = os.path.join(layout.DATA, "steps.h5")
    long = jshear.sweep("dem", **dict(DEM_SCENE, seeds=2, n_blocks=4, vw=[1.0],
                                      sample_every=dt, duration=40 * dt, frames=True,
                                      observables=names, series=names, progress=False,
                                      out=path, packings=layout.path_of("size_t/packings")))
    t = long.data["time"]
    mass = summarise.grain_mass(long, path)
    one = summarise.ekin_split(long, 0.5 * (t[-2] + t[-1]), mass)
    pos, vel = long.frames["pos"][0, :, -1], long.frames["vel"][0, :, -1]
    n, n_bins = long.params["n_grains"], long.data["velocity_profile"].shape[-1]
    rw = long.params["wall_grain_diameter"] / 2
    flows = []
    for s in range(2):
        edges = np.linspace(long.params["z_bottom"] + rw, pos[s, -1, 1] - rw, n_bins + 1)
        z = np.clip(pos[s, :n, 1], edges[0], np.nextafter(edges[-1], 0))
        vsum, _ = np.histogram(z, bins=edges, weights=vel[s, :, 0])
        count, _ = np.histogram(z, bins=edges)
        flows.append(0.5 * mass[s] * np.sum(vsum**2 / np.maximum(count, 1)))
    assert long.frames["time"][-1] == pytest.approx(t[-1])
    np.testing.assert_allclose(one["flow"]["mean"], [np.mean(flows)], rtol=1e-5)
    np.testing.assert_allclose(one["profile"]["mean"], [0.0], atol=1e-9)


def test_a_part_that_blows_up_is_reported_and_the_others_run(tiny_study, monkeypatch):
    ran = []

    def fake(name, deadline):
        ran.append(name)
        if name == "dem_t":
            raise jshear.SimulationError("dem member {'vw': 10.0, 'seed': 0}: a grain escaped")
        return True
    monkeypatch.setattr(run, "run_part", fake)
    monkeypatch.setattr(jshear, "use_cpu_devices", lambda n: None)
    assert run.main(["dem_t", "meso_t"]) == 1
    assert ran == ["dem_t", "meso_t"]


def test_a_unit_in_progress_counts_its_chunks_done(tiny_study, monkeypatch):
    # A running sweep's file is a header over its commits: the chunks it has done come
    # from its last committed state (a header attribute would say none, and a unit nearly
    # done would be stopped as if it had not begun).
    monkeypatch.setattr(layout, "SPLIT", ("dem_t",))
    monkeypatch.setattr(layout, "parts", lambda: layout.with_units(_tiny_parts()))
    assert run.run_part("dem_t/packings", time.time() + 600)
    name = "dem_t/vw0.3"
    assert not run.run_part(name, time.time() + 1e-3)   # one chunk of 3, then stopped
    path = layout.path_of(name)
    walls = [json.loads(line)["wall_s"] for line in open(layout.COSTS)
             if json.loads(line)["part"] == name]
    assert jshear.load(path).chunks_done == 1
    assert run.remaining_s(name, path, 3) == pytest.approx(np.median(walls) * 2)


def test_a_units_first_chunk_does_not_stand_for_its_rate(tiny_study, monkeypatch):
    # A sitting's first chunk carries its compilation: until a unit has run a few chunks
    # of its own, its need comes from the cheapest unit of its part (itself included).
    monkeypatch.setattr(layout, "SPLIT", ("dem_t",))

    def cost(part, wall_s):
        with open(layout.COSTS, "a") as f:
            f.write(json.dumps({"part": part, "wall_s": wall_s}) + "\n")
    for _ in range(4):
        cost("dem_t/vw0.1", 10.0)
    cost("dem_t/packings", 1.0)
    cost("dem_t/vw0.3", 30.0)
    absent = os.path.join(layout.DATA, "none.h5")
    assert run.remaining_s("dem_t/vw0.3", absent, 5) == pytest.approx(50.0)
    cost("dem_t/vw0.3", 12.0)
    cost("dem_t/vw0.3", 13.0)
    assert run.remaining_s("dem_t/vw0.3", absent, 5) == pytest.approx(65.0)


@pytest.mark.parametrize("slope, said", [(0.0, "a fixed v_w, within 2 errors"),
                                         (1.0, "a fixed I, within 2 errors"),
                                         (0.5, "neither a fixed v_w nor a fixed I"),
                                         (None, "can't decide between")])
def test_the_position_verdict_names_what_the_exponent_allows(slope, said):
    """I ~ v_w / H at fixed pressure: a maximum at v_w ~ H^slope is a fixed v_w at 0 and
    a fixed I at 1; positions known to 2 % decide, to 60 % (None: slope 0.5) don't."""
    spread = 0.6 if slope is None else 0.02
    slope = 0.5 if slope is None else slope

    def at(x):
        return dict(at=x, lo=x / (1 + spread), hi=x * (1 + spread), edge=0.0, sys=0.0,
                    by={how: x for how in peaks.INTERPOLANTS})
    rows = [dict(H=H, complete=True, n_sb_max_vw=at(H ** slope)) for H in (20.0, 40.0, 80.0, 160.0)]
    fit = verdicts.position_scaling(rows, "n_sb_max_vw")
    assert abs(fit["a"] - slope) < 1e-9 and fit["used"] == [20, 40, 80, 160]
    assert verdicts.position_verdict(fit).startswith(said)


# -- the verdicts' statistics (studies/peaks.py) ---------------------------------------

def test_t_factor_and_chi2_tail_match_their_tables():
    # Student's t at 84.13 %: 1.8373 (1 dof), 1.3213 (2), 1.1966 (3), 1.0345 (15).
    for dof, table in ((1, 1.8373), (2, 1.3213), (3, 1.1966), (15, 1.0345)):
        assert abs(peaks.t_factor(dof) - table) < 2e-3, dof
    assert abs(peaks.chi2_sf(3.841, 1) - 0.05) < 1e-3
    assert abs(peaks.chi2_sf(5.991, 2) - 0.05) < 1e-3
    assert abs(peaks.chi2_sf(9.488, 4) - 0.05) < 1e-3


def test_extremum_finds_a_known_vertex_and_its_method_error():
    """A parabola in ln v with its top at v = 1.1, sampled on the study's grid: every
    interpolant finds it within the statistical error; a curve that is a parabola in v
    instead is found off by the ln-v parabola, and the systematic error covers that."""
    x = np.array([0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 1.4, 2.0, 3.0])
    sem = np.full(x.size, 0.02)
    p = peaks.extremum(x, 3 - 0.5 * np.log(x / 1.1) ** 2, sem, dof=3)
    assert p["lo"] < 1.1 < p["hi"] and p["edge"] == 0 and p["raw_at"] == 1.0
    assert abs(p["value"] - 3.0) < 0.01 < p["value_sem"] < 0.05
    skew = peaks.extremum(x, 3 - 0.8 * (x - 1.6) ** 2, sem, dof=3)
    assert abs(skew["by"]["parabola in v"] - 1.6) < 0.05
    assert abs(skew["at"] - 1.6) <= skew["sys"] + 0.5 * (skew["hi"] - skew["lo"])
    low = peaks.extremum(x, 1 + 0.5 * np.log(x / 0.5) ** 2, sem, dof=3, kind="min")
    assert low["lo"] < 0.5 < low["hi"]


def test_power_law_fits_one_and_refuses_a_bent_curve():
    H = np.array([20.0, 40.0, 80.0, 160.0])
    exact = peaks.power_law(H, 2 * H ** 0.5, 0.01 * 2 * H ** 0.5)
    assert abs(exact["b"] - 0.5) < 1e-9 and exact["chi2"] < 1e-9 and exact["p"] > 0.99
    bent = peaks.power_law(H, [1.8, 2.3, 2.9, 4.7], [0.03, 0.04, 0.1, 0.04])
    assert bent["p"] < 1e-3
    assert [round(s, 2) for s, _ in bent["local"]] == [0.35, 0.33, 0.70]


def test_v_eff_definitions_agree_on_a_straight_profile_and_part_on_slip():
    """A straight profile: both definitions give its half-range; a profile with a jump
    at each wall (slip) keeps the ends' value at the bins and the bulk's below it."""
    z = np.linspace(1.0, 39.0, 39)
    straight = 1 - 2 * (z - z[0]) / (z[-1] - z[0])     # v / v_w from 1 to -1
    entry = dict(vw=[2.0], profile=dict(z=[z.tolist()], v=[straight.tolist()],
                                        sem=[np.full(39, 0.01).tolist()]),
                 means=dict(ekin=dict(mean=[8.0], sem=[0.1])))
    v = verdicts.v_eff(entry, 0)
    assert abs(v["ends"][0] - 1) < 1e-12 and abs(v["bulk"][0] - 1) < 1e-9
    e = verdicts.ekin_over(entry, 0)
    assert abs(e["v_w"][0] - 2.0) < 1e-12 and abs(e["bulk"][0] - 2.0) < 1e-9
    slip = 0.6 * straight
    slip[[0, -1]] = [0.9, -0.9]
    entry["profile"]["v"] = [slip.tolist()]
    v = verdicts.v_eff(entry, 0)
    assert abs(v["ends"][0] - 0.9) < 1e-12 and abs(v["bulk"][0] - 0.6) < 1e-9


def test_a_longer_part_replaces_its_v_w_rows():
    base = dict(vw=[1.0, 3.0], means=dict(n_sb=dict(mean=[2.0, 3.0], sem=[0.1, 0.2])),
                settled=[True, False])
    longer = dict(vw=[3.0], means=dict(n_sb=dict(mean=[3.5], sem=[0.05])), settled=[True])
    e = verdicts.with_longer({"h160": base, "h160long": longer}, "h160")
    assert e["means"]["n_sb"]["mean"] == [2.0, 3.5] and e["settled"] == [True, True]
    assert e["replaced"] == [3.0] and base["means"]["n_sb"]["mean"] == [2.0, 3.0]


def test_verdict_table_on_the_committed_summary_says_what_it_cant_decide():
    rows = dict(verdicts.table(analysis.load(), draws=200))
    assert "can't decide" in rows["Fig. 6 at long40: E_kin / v² flat?"]
    assert rows["n_sb maximum, in v_w: a fixed v_w or a fixed I?"].startswith(
        ("can't decide", "a fixed", "neither"))
    heights = rows["n_sb maximum, in v_w, per H (lx = 20; stat from Student-t draws, sys over "
                   "4 interpolants)"]
    assert heights.count("H = ") == len(verdicts.height_entries(analysis.load()))
    assert "stat" in heights and "sys" in heights
    # long20 ran v_w = 1, 3 and 10: two log slopes for each of the three scales.
    assert rows["Fig. 6 at long20 (log slopes; flat within 2 errors)"].count("-10:") == 3
