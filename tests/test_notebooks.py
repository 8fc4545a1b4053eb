"""The notebooks run end to end at a tiny size, draw their figures, and compute numbers
inside the ranges their text and the paper state."""

import json
import os

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

HERE = os.path.dirname(os.path.abspath(__file__))
FOLDER = os.path.join(HERE, "..", "notebooks")
NOTEBOOKS = sorted(f for f in os.listdir(FOLDER) if f.endswith(".ipynb"))

pytestmark = pytest.mark.heavy  # each notebook runs its sweeps

# What each notebook computed, read from its kernel after its last cell: an expression of
# the notebook's own variables, printed as JSON.
VALUES = {
    "dem.ipynb": """dict(
        vw=res.vw, stress=res.mean("stress", DISCARD), n_sb=res.mean("n_sb", DISCARD),
        ekin_vw2=res.mean("ekin", DISCARD) / res.vw**2,
        inertial_number=res.mean("inertial_number", DISCARD),
        avalanches=[s.size for s in res.avalanche_sizes(discard=DISCARD)],
        gif=os.path.getsize(os.path.join(OUT, "dem_run.gif")))""",
    "meso.ipynb": """dict(
        delta=literal.delta, stress=literal.mean("stress"), n_sb=literal.mean("n_sb"),
        n_sb_merged=merged.mean("n_sb"))""",
    "mu_of_i.ipynb": """dict(
        vw=m["vw"], I=m["I"], mu=m["mu"], normal_stress=m["normal_stress"],
        nu_core=m["nu_core"], nu_gap=m["nu_gap"], mu_min=mu_min, b=b)""",
    "paper.ipynb": """dict(
        vw=dem.vw, dem_stress=dem.mean("stress", DISCARD), dem_n_sb=dem.mean("n_sb", DISCARD),
        delta=meso.delta, meso_stress=meso.mean("stress"), meso_n_sb=meso.mean("n_sb"),
        literal_n_sb=meso_literal.mean("n_sb"), claims=[key for key, _ in rows])""",
}
MARK = "jshear-notebook-values "


def _execute(name: str, tmp_path, monkeypatch):
    """The notebook executed at its tiny size with VALUES' cell after its last: its cells
    (stored outputs replaced) and the values."""
    monkeypatch.setenv("JSHEAR_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("JSHEAR_NOTEBOOK_OUT", str(tmp_path))
    nb = nbformat.read(os.path.join(FOLDER, name), as_version=4)
    stored = [c.get("outputs", []) for c in nb.cells]
    nb.cells.append(nbformat.v4.new_code_cell(
        "import json as _json, numpy as _np\n"
        f"print({MARK!r} + _json.dumps({VALUES[name]}, default=lambda x: _np.asarray(x).tolist()))"))
    NotebookClient(nb, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": FOLDER}}).execute()
    text = "".join(o.get("text", "") for o in nb.cells[-1].outputs)
    values = json.loads(text[text.index(MARK) + len(MARK):])
    return nb.cells[:-1], stored, {k: np.asarray(v) if isinstance(v, list) else v
                                   for k, v in values.items()}


def _pngs(outputs) -> int:
    return sum("image/png" in o.get("data", {}) for o in outputs)


def _check_dem(v):
    assert np.all(np.isfinite(v["stress"])) and np.all((v["stress"] > 0.1) & (v["stress"] < 1.0))
    # Fig. 4a: n_sb counts bands of at least 5 d in a gap of about 7 d: 0, 1 or 2.
    assert np.all((v["n_sb"] >= 0) & (v["n_sb"] <= 2)), v["n_sb"]
    assert np.all(v["ekin_vw2"] > 0) and np.all(np.isfinite(v["ekin_vw2"]))
    # Faster walls shear faster: I rises with v_w.
    assert np.all(v["inertial_number"] > 0) and np.all(np.diff(v["inertial_number"]) > 0)
    assert np.all(np.asarray(v["avalanches"]) >= 1) and v["gif"] > 1000


def _check_meso(v):
    s, delta = v["stress"], v["delta"]
    assert np.all(np.isfinite(s)) and delta[0] == 0.001
    assert 0.2 < s[0] < 0.25, s  # "Delta -> 0: a little below 1/4"
    for n_sb in (v["n_sb"], v["n_sb_merged"]):
        # Fig. 4b: one band at small Delta, several at intermediate Delta, none at Delta = 1
        # (every site fails at once: SPEC, "n_sb = 0 once Delta >= 1").
        assert np.all(n_sb >= 0) and n_sb[-1] == 0 and delta[-1] == 1.0, n_sb
        assert n_sb.max() > 1 and 0 < delta[np.argmax(n_sb)] < 1, n_sb
    assert np.all(v["n_sb_merged"] <= v["n_sb"] + 1e-12)  # merging only joins bands
    # Fig. 4: the stress's minimum at a smaller Delta than the n_sb maximum (the paper).
    assert delta[np.argmin(s)] < delta[np.argmax(v["n_sb_merged"])] <= delta[np.argmax(v["n_sb"])]


def _check_mu_of_i(v):
    # mu* = tau / P near da Cruz et al.'s mu_min ~ 0.22 (+ b I), in a tiny, short run;
    # the wall's normal stress is the applied P = 1; packing fractions in the range of
    # sheared discs (tests/test_mu_of_i.py's [0.70, 0.85]).
    assert np.all(v["I"] > 0) and np.all(np.isfinite(v["mu"]))
    assert np.all((v["mu"] > 0.15) & (v["mu"] < 0.8)), v["mu"]
    assert np.all(np.abs(v["normal_stress"] - 1) < 0.3), v["normal_stress"]
    for nu in (v["nu_core"], v["nu_gap"]):
        assert np.all((nu > 0.70) & (nu < 0.85)), nu
    assert np.isfinite(v["mu_min"]) and np.isfinite(v["b"])


def _check_paper(v):
    assert np.all((v["dem_stress"] > 0.1) & (v["dem_stress"] < 1.0)), v["dem_stress"]
    assert np.all((v["dem_n_sb"] >= 0) & (v["dem_n_sb"] <= 2)), v["dem_n_sb"]
    s, delta = v["meso_stress"], v["delta"]
    assert 0.2 < s[0] < 0.25 and delta[0] == 0.001, s
    for n_sb in (v["meso_n_sb"], v["literal_n_sb"]):
        assert n_sb[-1] == 0 and n_sb.max() > 1 and 0 < delta[np.argmax(n_sb)] < 1, n_sb
        assert delta[np.argmin(s)] < delta[np.argmax(n_sb)]  # "at different Delta"
    assert len(v["claims"]) == 8


CHECKS = {"dem.ipynb": _check_dem, "meso.ipynb": _check_meso,
          "mu_of_i.ipynb": _check_mu_of_i, "paper.ipynb": _check_paper}


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_draws_its_figures_and_numbers_in_range(name, monkeypatch, tmp_path):
    cells, stored, values = _execute(name, tmp_path, monkeypatch)
    # Every cell whose committed outputs hold a figure draws one again.
    plotting = [i for i, outputs in enumerate(stored) if _pngs(outputs)]
    assert plotting, name
    assert [i for i in plotting if not _pngs(cells[i].get("outputs", []))] == [], name
    CHECKS[name](values)
