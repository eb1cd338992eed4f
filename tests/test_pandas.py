"""IOData.from_dataframe / to_dataframe (nlid.data._pandas): names, sample time, round trips."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from nlid import IOData, merge


@pytest.fixture
def pd():
    return pytest.importorskip("pandas")


def _record(N: int = 6, Ts: float = 0.25, **kw) -> IOData:
    k = np.arange(N, dtype=float)
    return IOData(np.column_stack([k**2, -k]), np.sin(k), Ts, output_names=["pos", "speed"],
                  input_names=["torque"], output_units=["m", "m/s"], input_units="N·m", **kw)


def test_without_pandas_the_error_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas now raises ImportError
    with pytest.raises(ImportError, match=r"to_dataframe needs pandas.*pip install pandas"):
        _record().to_dataframe()
    with pytest.raises(ImportError, match=r"from_dataframe needs pandas.*pip install pandas"):
        IOData.from_dataframe(object(), outputs="y")


def test_round_trip_keeps_names_units_time_and_values(pd) -> None:
    d = _record(tstart=1.5, name="arm", score_from=2)
    df = d.to_dataframe()
    assert list(df.columns) == ["pos", "speed", "torque"] and df.index.name == "time"
    np.testing.assert_array_equal(df.index.to_numpy(), d.time)
    np.testing.assert_array_equal(df[["pos", "speed"]].to_numpy(), d.y)
    np.testing.assert_array_equal(df["torque"].to_numpy(), d.u[:, 0])
    back = IOData.from_dataframe(df)
    assert back == d and back.Ts == 0.25 and back.tstart == 1.5
    # the roles can be chosen anew: speed as an input
    other = IOData.from_dataframe(df, outputs=["pos"], inputs=["speed", "torque"])
    assert other.input_names == ["speed", "torque"] and other.input_units == ["m/s", "N·m"]


def test_round_trip_of_several_experiments(pd) -> None:
    d = merge(_record(6), _record(4, tstart=2.0))
    df = d.to_dataframe()
    assert list(df.index.names) == ["experiment", "time"] and len(df) == 10
    back = IOData.from_dataframe(df)
    assert back == d and back.N == [6, 4] and back.experiment_names == ["Exp1", "Exp2"]


def test_sample_time_from_a_datetime_index(pd) -> None:
    idx = pd.date_range("2024-05-01 12:00", periods=8, freq="20ms")
    df = pd.DataFrame({"u": np.arange(8.0), "y": np.arange(8.0) ** 2}, index=idx)
    d = IOData.from_dataframe(df, outputs="y", inputs="u")
    assert d.Ts == pytest.approx(0.02, rel=1e-12) and d.tstart == 0.0
    assert d.output_names == ["y"] and d.input_names == ["u"]
    np.testing.assert_array_equal(d.y[:, 0], np.arange(8.0) ** 2)


def test_sample_time_from_a_timedelta_index_keeps_the_start(pd) -> None:
    idx = pd.to_timedelta(np.arange(5) * 0.5 + 3.0, unit="s")
    df = pd.DataFrame({"y": np.ones(5)}, index=idx)
    d = IOData.from_dataframe(df, outputs="y")
    assert d.Ts == pytest.approx(0.5) and d.tstart == pytest.approx(3.0) and d.nu == 0


def test_sample_time_from_a_time_column_or_a_named_one(pd) -> None:
    df = pd.DataFrame({"time": [10.0, 10.1, 10.2, 10.3], "u": [0, 1, 1, 0.0],
                       "y": [0, 0.1, 0.3, 0.2]})
    d = IOData.from_dataframe(df, outputs="y", inputs="u")
    assert d.Ts == pytest.approx(0.1) and d.tstart == pytest.approx(10.0)
    renamed = df.rename(columns={"time": "t [s]"})
    with pytest.raises(ValueError, match="no time stamps"):
        IOData.from_dataframe(renamed, outputs="y", inputs="u")
    d2 = IOData.from_dataframe(renamed, outputs="y", inputs="u", time="t [s]")
    assert d2.Ts == pytest.approx(0.1)
    assert IOData.from_dataframe(renamed, outputs="y", inputs="u", Ts=0.1).Ts == 0.1


def test_uneven_time_stamps_are_refused(pd) -> None:
    df = pd.DataFrame({"y": [0.0, 1.0, 2.0, 3.0]}, index=pd.Index([0, 0.1, 0.2, 0.4],
                                                                     name="time"))
    with pytest.raises(ValueError, match="uniformly spaced"):
        IOData.from_dataframe(df, outputs="y")


def test_given_Ts_must_agree_with_the_time_stamps(pd) -> None:
    idx = pd.date_range("2024-01-01", periods=4, freq="100ms")
    df = pd.DataFrame({"y": np.arange(4.0)}, index=idx)
    assert IOData.from_dataframe(df, outputs="y", Ts=0.1).Ts == 0.1
    with pytest.raises(ValueError, match=r"'Ts' is 0.5 s but the DataFrame's DatetimeIndex is "
                                         r"spaced 0.1 s"):
        IOData.from_dataframe(df, outputs="y", Ts=0.5)


def test_bad_columns_name_the_problem(pd) -> None:
    df = pd.DataFrame({"time": [0.0, 1.0, 2.0], "y": [1.0, 2, 3], "u": [0.0, 1, 0],
                       "label": ["a", "b", "c"], "z": [1j, 2j, 3j]})
    with pytest.raises(ValueError, match=r"'inputs': no column\(s\) \['torque'\].*columns are"):
        IOData.from_dataframe(df, outputs="y", inputs="torque")
    with pytest.raises(ValueError, match=r"column 'label' must hold numbers; got dtype"):
        IOData.from_dataframe(df, outputs="y", inputs="label")
    with pytest.raises(ValueError, match=r"column 'z' holds complex numbers"):
        IOData.from_dataframe(df, outputs="z", inputs="u")
    with pytest.raises(ValueError, match=r"both as outputs and as inputs"):
        IOData.from_dataframe(df, outputs="y", inputs=["u", "y"])
    with pytest.raises(ValueError, match="name at least one output column"):
        IOData.from_dataframe(df)
    dup = pd.DataFrame(np.ones((3, 2)), columns=["y", "y"])
    with pytest.raises(ValueError, match=r"several columns named \['y'\]"):
        IOData.from_dataframe(dup, outputs="y", Ts=1.0)
    with pytest.raises(TypeError, match="'df' must be a pandas DataFrame; got dict"):
        IOData.from_dataframe({"y": [1.0]}, outputs="y")


def test_missing_cells_follow_the_missing_rule(pd) -> None:
    df = pd.DataFrame({"y": [0.0, np.nan, 2.0, 3.0]}, index=pd.Index([0.0, 1, 2, 3],
                                                                     name="time"))
    with pytest.raises(ValueError, match="missing="):
        IOData.from_dataframe(df, outputs="y")
    d = IOData.from_dataframe(df, outputs="y", missing="interpolate")
    np.testing.assert_allclose(d.y[:, 0], [0.0, 1.0, 2.0, 3.0])
