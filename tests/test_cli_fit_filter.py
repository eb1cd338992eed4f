"""``nlid fit`` and ``nlid filter`` end to end on the cascaded-tanks CSV, as a new user would."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import nlid
from nlid._cli import main


@pytest.fixture(scope="module")
def tanks_csv(shared_data) -> Path:
    path = shared_data / "cascaded_tanks" / "dataBenchmark.csv"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    return path


@pytest.fixture(scope="module")
def hw_file(tanks_csv, tmp_path_factory) -> Path:
    """The brief's command: no --ts (the CSV's Ts column is used), default search budget."""
    out = tmp_path_factory.mktemp("cli") / "m.nlid"
    assert main(["fit", str(tanks_csv), "--inputs", "uEst", "--outputs", "yEst", "--model", "hw",
                 "--orders", "2,2,1", "-o", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def filtered(tanks_csv, hw_file) -> Path:
    """``nlid filter`` of the validation record with the saved HW model (10-step-ahead)."""
    out = hw_file.with_name("est.csv")
    assert main(["filter", str(hw_file), str(tanks_csv), "--inputs", "uVal", "--outputs", "yVal",
                 "--kind", "ekf", "--correct-every", "10", "-o", str(out)]) == 0
    return out


def _read_table(text: str) -> tuple[list[str], np.ndarray]:
    lines = text.strip().splitlines()
    return lines[0].split(","), np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])


def _val_data(csv: Path) -> nlid.IOData:
    return nlid.IOData.from_csv(csv, outputs=["yVal"], inputs=["uVal"], Ts="Ts")


@pytest.mark.slow
def test_fit_hw_then_filter_file(tanks_csv, hw_file, filtered):
    m = nlid.load(hw_file)
    assert isinstance(m, nlid.HammersteinWiener)
    assert m.Ts == 4.0 and m.input_names == ["uEst"] and m.output_names == ["yEst"]
    assert m.report.fit_percent[0] > 70.0  # simulation fit on the estimation data
    assert m.process_noise_variance is not None
    header, table = _read_table(filtered.read_text())
    assert header == ["time", "yEst (predicted)", "x1", "x2"]
    assert table.shape == (1024, 4)
    np.testing.assert_allclose(table[:, 0], 4.0 * np.arange(1024))
    # The same as the Python API, to the 10 digits printed.
    val = _val_data(tanks_csv)
    # The validation columns are named uVal/yVal, the model's uEst/yEst: say "I know".
    ref = nlid.run_filter(nlid.estimator(m.state_space(), "ekf"), val, correct_every=10,
                          check_names=False)
    with pytest.raises(ValueError, match="input names \\['uVal'\\] differ"):
        nlid.run_filter(nlid.estimator(m.state_space(), "ekf"), val, correct_every=10)
    np.testing.assert_allclose(table[:, 1], ref.outputs[:, 0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(table[:, 2:], ref.states, rtol=1e-9, atol=1e-9)
    assert nlid.fit_percent(val.y, table[:, 1:2])[0] > 50.0


def test_streaming_from_stdin_matches_file(tanks_csv, hw_file, filtered, monkeypatch, capsys):
    val = _val_data(tanks_csv)
    lines = [f"{float(u)!r},{float(y)!r}" for u, y in zip(val.u[:, 0], val.y[:, 0],
                                                         strict=True)]
    lines[5] = lines[5].split(",")[0] + ","  # a missing measurement: an empty output field
    lines.insert(3, "# comment lines and blank lines are skipped")
    lines.insert(4, "")
    monkeypatch.setattr(sys, "stdin", io.StringIO("\n".join(lines) + "\n"))
    assert main(["filter", str(hw_file), "-", "--kind", "ekf", "--correct-every", "10"]) == 0
    cap = capsys.readouterr()
    assert "1024 samples" in cap.err and "samples/s" in cap.err
    header, table = _read_table(cap.out)
    assert header == ["time", "yEst (predicted)", "x1", "x2"]
    # Sample 5 is never corrected with correct_every=10, so the missing value changes nothing.
    _, ref = _read_table(filtered.read_text())
    np.testing.assert_allclose(table, ref, rtol=1e-9, atol=1e-9)


class _Terminal(io.StringIO):
    """Standard error as a terminal: where progress bars draw unless told not to."""

    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("kind, quiet", [("arx", False), ("oe", False),
                                         pytest.param("oe", True, marks=pytest.mark.slow)])
def test_fit_linear_and_filter(kind, quiet, tanks_csv, tmp_path, capsys, monkeypatch):
    path = tmp_path / f"{kind}.nlid"
    tty, captured = _Terminal(), sys.stderr
    monkeypatch.setattr(sys, "stderr", tty)
    assert main(["fit", str(tanks_csv), "--inputs", "uEst", "--outputs", "yEst", "--ts", "4",
                 "--model", kind, "--orders", "2,2,1", "-o", str(path)]
                + (["-q"] if quiet else [])) == 0
    printed = capsys.readouterr().out
    assert f"Saved to {path}" in printed
    # the search's bar on a terminal (arx has none), the model display: both off with --quiet
    assert ("\r" in tty.getvalue()) is (kind == "oe" and not quiet)
    assert ("Status:" in printed) is not quiet
    if quiet:
        assert printed.strip().splitlines() == [printed.strip()]
    monkeypatch.setattr(sys, "stderr", captured)
    m = nlid.load(path)
    est = nlid.IOData.from_csv(tanks_csv, outputs=["yEst"], inputs=["uEst"], Ts=4.0)
    ref = nlid.arx(est, (2, 2, 1)) if kind == "arx" else nlid.oe(est, (2, 2, 1), max_iter=20)
    np.testing.assert_array_equal(m.B, ref.B)
    np.testing.assert_array_equal(m.F if kind == "oe" else m.A, ref.F if kind == "oe" else ref.A)
    out = tmp_path / "est.csv"
    assert main(["filter", str(path), str(tanks_csv), "--inputs", "uVal", "--outputs", "yVal",
                 "--kind", "ekf", "--correct-every", "10", "-o", str(out)]
                + (["--quiet"] if quiet else [])) == 0
    assert ("10-step-ahead predicted outputs" in capsys.readouterr().err) is not quiet
    _, table = _read_table(out.read_text())
    assert table.shape[0] == 1024 and np.all(np.isfinite(table))


def test_user_errors_are_messages_not_tracebacks(tanks_csv, hw_file, tmp_path):
    no_ts = tmp_path / "no_ts.csv"
    no_ts.write_text("u,y\n1,2\n2,3\n3,4\n")
    with pytest.raises(SystemExit, match="--ts SECONDS"):
        main(["fit", str(no_ts), "--inputs", "u", "--outputs", "y", "--model", "arx",
              "-o", str(tmp_path / "x.nlid")])
    with pytest.raises(SystemExit, match="unknown column 'yEstimated'"):
        main(["fit", str(tanks_csv), "--inputs", "uEst", "--outputs", "yEstimated", "--model",
              "arx", "-o", str(tmp_path / "x.nlid")])
    with pytest.raises(SystemExit, match="no such data file"):
        main(["fit", str(tmp_path / "missing.csv"), "--inputs", "u", "--outputs", "y",
              "--model", "arx", "-o", str(tmp_path / "x.nlid")])
    bad = tmp_path / "bad.nlid"
    bad.write_bytes(hw_file.read_bytes()[:500])
    with pytest.raises(SystemExit, match="cannot load the model"):
        main(["filter", str(bad), str(tanks_csv), "--inputs", "uVal", "--outputs", "yVal"])


@pytest.mark.slow
def test_console_script(tanks_csv, tmp_path, capsys):
    model = tmp_path / "arx.nlid"
    assert main(["fit", str(tanks_csv), "--inputs", "uEst", "--outputs", "yEst", "--model", "arx",
                 "--orders", "2,2,1", "-o", str(model)]) == 0
    exe = Path(sys.executable).with_name("nlid")  # the installed console script
    cmd = [str(exe)] if exe.is_file() else [sys.executable, "-m", "nlid._cli"]
    val = _val_data(tanks_csv)
    stdin = "".join(f"{float(u)!r},{float(y)!r}\n"
                    for u, y in zip(val.u[:50, 0], val.y[:50, 0], strict=True))
    proc = subprocess.run(cmd + ["filter", str(model), "-", "--correct-every", "10"],
                          input=stdin, check=True, capture_output=True, text=True, timeout=120)
    header, table = _read_table(proc.stdout)
    assert header[:2] == ["time", "yEst (predicted)"] and table.shape == (50, 2 + nlid.load(
        model).nx)
    assert "50 samples" in proc.stderr
    # the online output equals the in-process streaming run
    monkeypatch = pytest.MonkeyPatch()
    monkeypatch.setattr(sys, "stdin", io.StringIO(stdin))
    try:
        capsys.readouterr()
        assert main(["filter", str(model), "-", "--correct-every", "10"]) == 0
    finally:
        monkeypatch.undo()
    assert capsys.readouterr().out == proc.stdout
