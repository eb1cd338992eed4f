"""The command line: ``nlid demo`` end to end and the argument handling."""

import io
import subprocess
import sys

import pytest

from nlid._cli import main

FIGURES = ["data", "narx_compare", "narx_scopes", "hw_compare", "hw_states", "hw_scopes",
           "nss_compare", "nss_scopes", "greybox_compare_est", "greybox_compare_val",
           "greybox_scopes"]


LABELS = {"narx": "Nonlinear ARX (wavelet network)", "hw": "Hammerstein-Wiener [7 7 1]",
          "nss": "Neural state space (14 lagged states)", "greybox": "Grey box, predictor form"}


# One family in the default run (the report, the figures and the summary are built by the
# same code for each); all four, as `nlid demo --quick` runs them, in the slow run.
@pytest.mark.parametrize("models", [("hw",),
                                    pytest.param(("narx", "hw", "nss", "greybox"),
                                                 marks=pytest.mark.slow)])
def test_quick_demo_end_to_end(tmp_path, capsys, models):
    out = tmp_path / "report"
    assert main(["demo", "--out", str(out), "--quick", "--models", ",".join(models)]) == 0
    html = (out / "index.html").read_text(encoding="utf-8")
    names = [n for n in FIGURES if n == "data" or n.split("_")[0] in models]
    for name in names:  # every figure the report promises, written and linked
        assert (out / f"{name}.png").stat().st_size > 10_000, name
        assert f'src="{name}.png"' in html, name
    assert "<h2>Summary</h2>" in html
    for key in models:
        assert LABELS[key].split(" (")[0].split(" [")[0].split(",")[0] in html
    printed = capsys.readouterr().out
    assert "estimation data" in printed and "validation data" in printed
    assert "Sample time: 0.005 seconds" in printed
    assert "EKF: 10-step fit" in printed and "total time" in printed
    # the console summary: a header row and a rule above one aligned row per model
    lines = printed.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.strip().startswith("model "))
    cells = [c.strip() for c in lines[head].split("|")]
    assert cells[:4] == ["model", "est. fit", "val. sim", "val. 10-step"] and len(cells) == 11
    assert set(lines[head + 1].strip()) <= {"-", "+"}
    rows = lines[head + 2:head + 2 + len(models)]
    assert [r.split("|")[0].strip() for r in rows] == [LABELS[k] for k in models]
    assert {len(r) for r in rows} == {len(lines[head])}  # aligned columns


def test_demo_bad_options(tmp_path):
    # a user error ends with one line, not a traceback
    with pytest.raises(SystemExit, match="nlid: error: 'models'"):
        main(["demo", "--out", str(tmp_path), "--models", "narx,bogus"])


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "demo" in capsys.readouterr().out


def test_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.startswith("nlid ")


def test_unknown_option_fails():
    with pytest.raises(SystemExit):
        main(["demo", "--no-such-option"])


def test_console_script_module_runs():
    out = subprocess.run([sys.executable, "-m", "nlid._cli", "--version"], capture_output=True,
                         text=True, check=True)
    assert out.stdout.startswith("nlid ")


@pytest.mark.slow
def test_demo_on_user_data(tmp_path, shared_data, capsys, monkeypatch):
    csv = shared_data / "cascaded_tanks" / "dataBenchmark.csv"
    out = tmp_path / "tanks"
    tty, captured = io.StringIO(), sys.stderr
    tty.isatty = lambda: True  # type: ignore[method-assign]  # where bars would draw
    monkeypatch.setattr(sys, "stderr", tty)
    assert main(["demo", "--data", str(csv), "--inputs", "uEst", "--outputs", "yEst",
                 "--models", "hw", "--quick", "--out", str(out), "--quiet"]) == 0
    monkeypatch.setattr(sys, "stderr", captured)
    html = (out / "index.html").read_text(encoding="utf-8")
    assert 'src="hw_scopes.png"' in html and "Hammerstein-Wiener" in html
    assert "Sample time: 4 seconds" in html
    # --quiet: only the report's path, and no progress bar even on a terminal
    assert capsys.readouterr().out == f"{out / 'index.html'}\n"
    assert tty.getvalue() == ""
    with pytest.raises(SystemExit, match="grey-box"):
        main(["demo", "--data", str(csv), "--inputs", "uEst", "--outputs", "yEst",
              "--out", str(out)])
