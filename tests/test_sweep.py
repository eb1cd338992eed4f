"""``nlid.sweep``: grids, the checks made before submitting, and runs on a real LocalCluster.

The reference of every distributed run is the serial run of the same points in this process
(``client="serial"``): the metrics must be equal and the returned models simulate identically.
The metrics themselves are checked against the models' own reports and ``nlid.compare``.
"""

from __future__ import annotations

import json
import math
import sys
import threading

import numpy as np
import pytest

import nlid
from nlid._cli import main
from nlid.scale._grid import check_fit_keys, grid_points

distributed = pytest.importorskip("distributed")

_RNG = np.random.default_rng(7)
_U = _RNG.normal(size=500)
# y(t) = 0.6 y(t-1) + 0.5 u(t-1) + 0.2 u(t-2) + noise: an ARX(1, 2, 1) system
_Y = np.zeros(500)
for _t in range(2, 500):
    _Y[_t] = 0.6 * _Y[_t - 1] + 0.5 * _U[_t - 1] + 0.2 * _U[_t - 2]
_Y += 0.02 * _RNG.normal(size=500)
DATA = nlid.IOData(_Y[:350], _U[:350], 1.0, name="estimation")
VAL = nlid.IOData(_Y[350:], _U[350:], 1.0, name="validation")


def fit_arx(d, na, nb):
    """A grid-point fit; na = 0 stands for a point that fails."""
    if na == 0:
        raise RuntimeError("na = 0 is not a model")
    return nlid.arx(d, (na, nb, 1))


def fit_oe(d, nb, nf, max_iter=10):
    return nlid.oe(d, (nb, nf, 1), max_iter=max_iter)


def fit_kwargs(d, **opts):
    return nlid.arx(d, (opts["na"], opts["nb"], 1))


def fit_without_data(na):
    return nlid.arx(DATA, (na, 1, 1))


def not_a_model(d, na):
    return float(na)


GRID = {"na": [0, 1, 2], "nb": [1, 2]}


# --------------------------------------------------------------------------- grids and checks
def test_dict_grid_is_the_cartesian_product_first_key_slowest():
    pts = grid_points({"a": [1, 2], "b": ("x", "y", "z")})
    assert pts == [{"a": a, "b": b} for a in (1, 2) for b in ("x", "y", "z")]


def test_list_grid_is_taken_as_given():
    pts = [{"na": 1, "nb": 2}, {"na": 3}]
    assert grid_points(pts) == pts and grid_points(pts)[0] is not pts[0]


@pytest.mark.parametrize("grid, err, match", [
    ({}, ValueError, "'grid' is empty"),
    ([], ValueError, "'grid' is an empty list"),
    ({"na": []}, ValueError, r"'grid\['na'\]' is an empty list"),
    ({"na": 2}, TypeError, r"'grid\['na'\]' must be a list.*\[2\]"),
    ([{"na": 1}, 3], TypeError, r"'grid\[1\]' must be a dict"),
    ({"aic": [1]}, ValueError, "also a column"),
    ({"not a name": [1]}, ValueError, "identifiers"),
    ("na=1", TypeError, "'grid' must be"),
])
def test_bad_grids(grid, err, match):
    with pytest.raises(err, match=match):
        grid_points(grid)


def test_unknown_keys_are_named_before_anything_is_submitted(monkeypatch):
    def no_cluster(*a, **k):
        raise AssertionError("a cluster was started")

    monkeypatch.setattr(distributed, "LocalCluster", no_cluster)
    with pytest.raises(ValueError, match=r"\['nc', 'nd'\] are not parameters of 'fit' "
                       r"\(fit_arx\); first in point 1.*accepts: na, nb"):
        nlid.sweep(fit_arx, [{"na": 1, "nb": 1}, {"na": 1, "nb": 1, "nd": 2, "nc": 0}],
                   data=DATA, progress=False)
    with pytest.raises(ValueError, match=r"point 0 .* does not give \['nb'\]"):
        nlid.sweep(fit_arx, {"na": [1]}, data=DATA, progress=False)


def test_keyword_catch_all_accepts_every_key_and_data_needs_a_positional():
    check_fit_keys(fit_kwargs, [{"na": 1, "nb": 1, "anything": 3}], with_data=True)
    with pytest.raises(TypeError, match="no positional parameter for 'data'"):
        check_fit_keys(lambda *, na: None, [{"na": 1}], with_data=True)
    with pytest.raises(TypeError, match="'fit' must be a function"):
        check_fit_keys(3, [{"na": 1}], with_data=False)
    # without data the first parameter is a grid key like the others
    with pytest.raises(ValueError, match=r"does not give \['d'\].*pass data="):
        check_fit_keys(fit_arx, [{"na": 1, "nb": 1}], with_data=False)


def test_bad_arguments():
    with pytest.raises(TypeError, match="'validation' must be IOData"):
        nlid.sweep(fit_arx, GRID, data=DATA, validation=VAL.y, client="serial")
    with pytest.raises(ValueError, match="'n_workers' must be a positive integer"):
        nlid.sweep(fit_arx, GRID, data=DATA, n_workers=0)
    with pytest.raises(ValueError, match="cannot be combined"):
        nlid.sweep(fit_arx, GRID, data=DATA, client="serial", n_workers=2)
    with pytest.raises(ValueError, match="'client' must be .* got 'local'"):
        nlid.sweep(fit_arx, GRID, data=DATA, client="local")
    with pytest.raises(TypeError, match="'client' must be a dask.distributed.Client"):
        nlid.sweep(fit_arx, GRID, data=DATA, client=object())


# --------------------------------------------------------------------------- serial runs
@pytest.fixture(scope="module")
def serial():
    return nlid.sweep(fit_arx, GRID, data=DATA, validation=VAL, client="serial", progress=False)


def test_serial_metrics_are_the_reports_and_compare(serial):
    assert [r.point for r in serial] == grid_points(GRID)
    for r in serial:
        if r.point["na"] == 0:
            continue
        m = nlid.arx(DATA, (r.point["na"], r.point["nb"], 1))
        rep = m.report
        assert r.ok and r.error == ""
        assert (r.fit_percent, r.mse, r.fpe, r.aic, r.bic, r.n_params) == (
            float(np.mean(rep.fit_percent)), rep.mse, rep.fpe, rep.aic, rep.bic, rep.n_params)
        assert r.validation_fit_percent == float(np.mean(nlid.compare(VAL, m).fits[m.name or
                                                                                    "model1"]))
        np.testing.assert_array_equal(serial.models[r.index].simulate(VAL).y, m.simulate(VAL).y)


def test_a_failing_point_is_recorded_and_the_sweep_goes_on(serial):
    failed = serial.failed
    assert [r.point for r in failed] == [{"na": 0, "nb": 1}, {"na": 0, "nb": 2}]
    assert failed[0].error == "RuntimeError: na = 0 is not a model"
    assert "fit_arx" in failed[0].traceback
    assert math.isnan(failed[0].aic) and failed[0].model_bytes is None
    assert serial.models[failed[0].index] is None
    with pytest.raises(ValueError, match="produced no model: RuntimeError"):
        failed[0].load_model()
    assert len(serial.failed) == 2 and sum(r.ok for r in serial) == 4


def test_best_maximises_fits_and_minimises_errors(serial):
    ok = [r for r in serial if r.ok]
    for metric, pick in (("fit_percent", max), ("validation_fit_percent", max), ("mse", min),
                         ("fpe", min), ("aic", min), ("bic", min)):
        want = pick(ok, key=lambda r, m=metric: getattr(r, m))
        assert serial.best(metric).index == want.index, metric
    # the true structure (1, 2) wins on the criteria that charge for parameters
    assert serial.best("bic").point == {"na": 1, "nb": 2}
    assert serial.best().index == serial.best("validation_fit_percent").index
    assert serial.best_model("bic") is serial.models[serial.best("bic").index]
    with pytest.raises(ValueError, match="'metric' must be one of"):
        serial.best("r2")


def test_no_success_and_unsaveable_results_are_clear():
    res = nlid.sweep(not_a_model, {"na": [1, 2]}, data=DATA, client="serial", progress=False)
    assert res[0].error.startswith("fit returned float, which cannot be saved as an nlid model")
    with pytest.raises(ValueError, match="no grid point has a value of 'aic'; 2 of 2 points "
                       "failed, the first with fit returned float"):
        res.best()


def test_without_data_the_point_is_all_the_arguments():
    res = nlid.sweep(fit_without_data, {"na": [1, 2]}, client="serial", progress=False)
    assert [r.ok for r in res] == [True, True] and res.grid_keys == ["na"]
    assert res[1].aic == nlid.arx(DATA, (2, 1, 1)).report.aic


def test_table_text(serial):
    text = str(serial)
    lines = text.splitlines()
    assert lines[0].startswith("sweep of 6 point(s) on 1 worker(s): 4 succeeded, 2 failed")
    assert lines[1].split() == ["#", "na", "nb", "fit", "%", "val", "fit", "%", "MSE", "FPE",
                                "AIC", "BIC", "time", "s", "error"]
    assert lines[2].endswith("RuntimeError: na = 0 is not a model")
    assert f"{serial[3].fit_percent:.2f}" in lines[5]
    assert lines[-1] == f"best by validation_fit_percent: point {serial.best().index}"


def test_to_pandas(serial):
    pd = pytest.importorskip("pandas")
    df = serial.to_pandas()
    assert isinstance(df, pd.DataFrame)
    assert list(df.columns[:3]) == ["na", "nb", "fit_percent"]
    assert df.loc[3, "aic"] == serial[3].aic and df.loc[0, "error"] == serial[0].error


def test_to_pandas_without_pandas(serial, monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas now raises ImportError
    with pytest.raises(ImportError, match="to_pandas needs pandas"):
        serial.to_pandas()


# --------------------------------------------------------------------------- real clusters
def _assert_same(a, b):
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        assert ra.point == rb.point and ra.error == rb.error
        for m in ("fit_percent", "validation_fit_percent", "mse", "fpe", "aic", "bic"):
            va, vb = getattr(ra, m), getattr(rb, m)
            assert va == vb or (math.isnan(va) and math.isnan(vb)), (ra.index, m, va, vb)
        if ra.ok:
            np.testing.assert_array_equal(a.models[ra.index].simulate(VAL).y,
                                          b.models[rb.index].simulate(VAL).y)


def test_local_cluster_of_two_workers_equals_the_serial_run(serial):
    res = nlid.sweep(fit_arx, GRID, data=DATA, validation=VAL, n_workers=2, progress=False)
    assert res.n_workers == 2
    _assert_same(res, serial)
    assert res.failed[0].error == "RuntimeError: na = 0 is not a model"


@pytest.fixture(scope="module")
def cluster():
    """A user's cluster: two single-threaded worker processes."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as c:
        yield c


@pytest.mark.slow
def test_user_client_runs_the_same_code_and_a_closed_client_is_refused(cluster):
    grid = {"nb": [1, 2], "nf": [1]}
    ref = nlid.sweep(fit_oe, grid, data=DATA, validation=VAL, client="serial", progress=False)
    client = distributed.Client(cluster)
    res = nlid.sweep(fit_oe, grid, data=DATA, validation=VAL, client=client, progress=False)
    assert res.n_workers == 2
    _assert_same(res, ref)
    client.close()
    with pytest.raises(ValueError, match="'client' is not connected \\(its status is "
                       "'closed'\\)"):
        nlid.sweep(fit_oe, grid, data=DATA, client=client)


def test_a_fit_that_cannot_be_sent_is_refused_at_submit(cluster):
    lock = threading.Lock()

    def fit(na):
        with lock:
            return fit_without_data(na)

    with distributed.Client(cluster) as client:
        with pytest.raises(TypeError, match="'fit' cannot be sent to the Dask workers"):
            nlid.sweep(fit, {"na": [1]}, client=client, progress=False)


# --------------------------------------------------------------------------- command line
def test_cli_sweep_end_to_end(tmp_path, capsys, cluster):
    data, val = tmp_path / "est.npz", tmp_path / "val.npz"
    DATA.to_npz(data)
    VAL.to_npz(val)
    grid = tmp_path / "grid.toml"
    grid.write_text('orders = [[1, 1, 1], [1, 2, 1], "2,2,1"]\n')
    out = tmp_path / "best.nlid"
    assert main(["sweep", str(grid), str(data), "--model", "arx", "--validation", str(val),
                 "--scheduler", cluster.scheduler_address, "--metric", "bic", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "sweep of 3 point(s) on 2 worker(s): 3 succeeded, 0 failed" in printed
    assert "Best point 1 {'orders': (1, 2, 1)} saved to" in printed
    best = nlid.load(out)
    np.testing.assert_allclose(best.simulate(VAL).y, nlid.arx(DATA, (1, 2, 1)).simulate(VAL).y,
                               rtol=0, atol=1e-12)


def test_cli_sweep_points_file_and_errors(tmp_path, capsys):
    data = tmp_path / "est.npz"
    DATA.to_npz(data)
    pts = tmp_path / "grid.json"
    pts.write_text(json.dumps({"points": [{"orders": [1, 2, 1]}, {"model": "oe", "max_iter": 3}]}))
    assert main(["sweep", str(pts), str(data), "--model", "arx", "--serial"]) == 0
    assert "2 succeeded, 0 failed" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    for text, match in (("lag = [1, 2]", r"unknown key\(s\) \['lag'\]; a grid point may set"),
                        ("units = [0]", "grid point 0: units: expected a positive integer"),
                        ("orders = [[1, 2]]", "grid point 0: --orders needs three integers"),
                        ("focus = ['both']", "focus must be one of prediction, simulation"),
                        ("orders = [", "cannot read the grid file")):
        bad.write_text(text)
        with pytest.raises(SystemExit, match=match):
            main(["sweep", str(bad), str(data), "--model", "arx", "--serial"])
    with pytest.raises(SystemExit, match="unsupported grid file type '.txt'"):
        (tmp_path / "g.txt").write_text("x")
        main(["sweep", str(tmp_path / "g.txt"), str(data), "--model", "arx"])
