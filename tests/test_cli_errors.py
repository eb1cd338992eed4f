"""The command line answers user errors with one line, never a traceback (issue 18)."""

from __future__ import annotations

import io
import sys

import numpy as np
import pytest

import nlid
from nlid._cli import main


def _write_csv(path, n=200, ts=0.5, names=("u", "y"), with_ts=True, seed=0):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=n)
    y = np.zeros(n)
    for k in range(2, n):
        y[k] = 1.2 * y[k - 1] - 0.5 * y[k - 2] + 0.7 * u[k - 1]
    cols = list(names) + (["Ts"] if with_ts else [])
    rows = [cols] + [[repr(float(u[k])), repr(float(y[k]))] + ([f"{ts}"] if with_ts else [])
                     for k in range(n)]
    path.write_text("\n".join(",".join(r) for r in rows) + "\n")
    return path


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli_err")
    csv = _write_csv(d / "d.csv")
    model = d / "arx.nlid"
    assert main(["fit", str(csv), "--inputs", "u", "--outputs", "y", "--model", "arx",
                 "-o", str(model)]) == 0
    return d, csv, model


def _fails(argv, match):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code != 0
    if isinstance(exc.value.code, str):
        assert match in exc.value.code, exc.value.code
    return exc.value.code


def test_fit_option_errors(setup, tmp_path, capsys):
    d, csv, _ = setup
    base = ["fit", str(csv), "--inputs", "u", "--outputs", "y", "--model", "arx"]
    out = ["-o", str(tmp_path / "m.nlid")]
    _fails(base + ["--orders", "a,b,c"] + out, "--orders needs three integers na,nb,nk")
    _fails(base + ["--orders", "-1,2,1"] + out, "must be non-negative")
    _fails(base + ["--orders", "1,0,1"] + out, "nb (the number of input coefficients)")
    one = tmp_path / "one.csv"
    one.write_text("u,y,Ts\n1,2,1\n")
    _fails(["fit", str(one), "--inputs", "u", "--outputs", "y", "--model", "arx"] + out,
           "hold 1 sample(s)")
    for opt in ("--lags", "--units", "--breakpoints"):
        with pytest.raises(SystemExit) as exc:
            main(["fit", str(csv), "--inputs", "u", "--outputs", "y", "--model", "narx",
                  opt, "0"] + out)
        assert exc.value.code == 2
        assert "expected a positive integer; got 0" in capsys.readouterr().err


def test_fit_output_folder_checked_before_the_fit(setup, tmp_path, monkeypatch):
    _, csv, _ = setup

    def boom(*a, **k):  # the fit must not start
        raise AssertionError("fit started")

    monkeypatch.setattr(nlid, "arx", boom)
    _fails(["fit", str(csv), "--inputs", "u", "--outputs", "y", "--model", "arx",
            "-o", str(tmp_path / "missing" / "m.nlid")], "does not exist")
    _fails(["fit", str(csv), "--inputs", "u", "--outputs", "y", "--model", "arx",
            "-o", str(tmp_path)], "it is a folder")


def test_ctrl_c_is_one_line(setup, tmp_path, monkeypatch, capsys):
    _, csv, _ = setup

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(nlid, "arx", interrupted)
    assert main(["fit", str(csv), "--inputs", "u", "--outputs", "y", "--model", "arx",
                 "-o", str(tmp_path / "m.nlid")]) == 130
    assert capsys.readouterr().err.strip() == "nlid: interrupted"


def test_library_errors_become_messages(setup, tmp_path, monkeypatch):
    _, csv, _ = setup

    def bad(*a, **k):
        raise ValueError("'orders' something the estimator refuses")

    monkeypatch.setattr(nlid, "arx", bad)
    _fails(["fit", str(csv), "--inputs", "u", "--outputs", "y", "--model", "arx",
            "-o", str(tmp_path / "m.nlid")], "nlid: error: 'orders' something")


def test_filter_channel_count_ts_and_particles(setup, tmp_path, capsys):
    d, csv, model = setup
    out = ["-o", str(tmp_path / "e.csv")]
    _fails(["filter", str(model), str(csv), "--inputs", "u,y", "--outputs", "y"] + out,
           "the model has 1 input(s) but --inputs names 2")
    _fails(["filter", str(model), str(csv), "--inputs", "u", "--outputs", "y", "--ts", "1"]
           + out, "the data's sample time is 1 s but the model's is 0.5 s")
    with pytest.raises(SystemExit) as exc:
        main(["filter", str(model), str(csv), "--kind", "pf", "--particles", "0"] + out)
    assert exc.value.code == 2 and "expected a positive integer" in capsys.readouterr().err
    pf = ["filter", str(model), str(csv), "--inputs", "u", "--outputs", "y", "--kind", "pf",
          "--particles", "20"] + out
    _fails(pf + ["--regularization", "wide"], "--regularization must be 'auto' or a number")
    _fails(pf + ["--regularization", "2"], "'regularization' must be None, 'auto' or a bandwidth")
    assert main(pf + ["--proposal", "linearized", "--regularization", "auto", "--quiet"]) == 0
    # No Ts column and no --ts: the model's sample time is used.
    no_ts = _write_csv(tmp_path / "nots.csv", with_ts=False, seed=1)
    assert main(["filter", str(model), str(no_ts), "--inputs", "u", "--outputs", "y"] + out) == 0
    assert "using the model's sample time 0.5 s" in capsys.readouterr().err
    table = np.loadtxt(tmp_path / "e.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(table[:3, 0], [0.0, 0.5, 1.0])


def test_help_shows_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["filter", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: ekf)" in text and "(default: 1000)" in text and "--missing" in text


def _stream(model, text, monkeypatch, *extra):
    monkeypatch.setattr(sys, "stdin", io.StringIO(text))
    return main(["filter", str(model), "-", *extra])


def test_stdin_non_finite_fields(setup, monkeypatch, capsys):
    _, _, model = setup
    good = "0.1,0.0\n0.2,0.1\n"
    capsys.readouterr()
    assert _stream(model, good + "0.3,inf\n0.1,\n0.4,0.2\n", monkeypatch) == 0
    io_ = capsys.readouterr()
    assert "line 3: output 1 is 'inf': treated as a missing measurement" in io_.err
    rows = io_.out.strip().splitlines()[1:]
    assert len(rows) == 5 and all(np.all(np.isfinite(np.array(r.split(","), float)))
                                  for r in rows)
    assert _stream(model, good + "nan,0.3\n", monkeypatch) == 0
    assert "line 3: input 1 is 'nan': holding the previous value" in capsys.readouterr().err
    for text, msg in ((good + "0.3,inf\n", "line 3 of standard input: output 1 is 'inf'"),
                      (good + ",0.3\n", "line 3 of standard input: input 1 is empty")):
        monkeypatch.setattr(sys, "stdin", io.StringIO(text))
        _fails(["filter", str(model), "-", "--missing", "error"], msg)
    monkeypatch.setattr(sys, "stdin", io.StringIO("nan,0.3\n"))
    _fails(["filter", str(model), "-"], "no earlier input to hold")
    monkeypatch.setattr(sys, "stdin", io.StringIO("0.1,abc\n"))
    _fails(["filter", str(model), "-"], "line 1 of standard input: output 1 is 'abc'")


def test_duplicate_csv_columns(setup, tmp_path):
    _, _, model = setup
    dup = tmp_path / "dup.csv"
    dup.write_text("u,y,y,Ts\n1,2,3,0.5\n2,3,4,0.5\n")
    _fails(["filter", str(model), str(dup), "--inputs", "u", "--outputs", "y"], "'y'")
