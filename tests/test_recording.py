"""The values of a recording, read back with Rerun's own dataframe API (a local Rerun
server and its catalog client, not mbctl's reader), against computations that share no
code with the run: the quintic of the study's [reference] written out by hand, and the
two-link arm's tip from its hand-derived kinematics (tests/conftest.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mbctl.study import run_study, study_from_dict

ROOT = Path(__file__).resolve().parents[1]
# a move that starts inside the run, so the reference is neither constant nor the tip
REF = {"kind": "quintic", "start": 0.0, "stop": 0.01, "move_time": 0.2, "rest_time": 0.1}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    config = study_from_dict(
        {"study": {"robot": str(ROOT / "robots" / "twolink.urdf"), "duration": 0.3, "name": "rec"},
         "reference": dict(REF)},
        None,
    )
    result = run_study(config, ["erd"], tmp_path_factory.mktemp("rec"), record=True)
    return config, result.recordings["erd"], result.results["erd"]


def read_columns(path: Path, entities: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Entity -> (time [s], scalar values) from Rerun's dataframe API, on the time index."""
    import rerun as rr

    out = {}
    with rr.server.Server(datasets={"run": [str(path)]}) as server:
        dataset = server.client().get_dataset("run")
        for entity in entities:
            table = dataset.filter_contents([entity]).reader(index="time").to_arrow_table()
            column = f"{entity}:Scalars:scalars"
            t = np.asarray(table.column("time").cast("int64")) * 1e-9
            values = table.column(column).to_pylist()
            keep = [i for i, v in enumerate(values) if v is not None]  # rows of other entities
            out[entity] = (t[keep], np.array([values[i][0] for i in keep]))
    return out


def quintic(t, start, stop, move_time):
    """The rest-to-rest quintic by hand: start + (stop - start) (10 s^3 - 15 s^4 + 6 s^5)."""
    s = np.clip(np.asarray(t) / move_time, 0.0, 1.0)
    return start + (stop - start) * (10 * s**3 - 15 * s**4 + 6 * s**5)


def test_the_recorded_reference_is_the_studys_reference(recorded):
    config, path, res = recorded
    (t, r), = read_columns(path, ["/reference/tip.x"]).values()
    n = res.t.size
    np.testing.assert_allclose(t, np.arange(n) * config.ts, atol=1e-9)
    expected = quintic(t, REF["start"], REF["stop"], REF["move_time"])
    np.testing.assert_allclose(r, expected, rtol=0, atol=1e-12)
    # the reference moves and differs from the tip by more than the tolerance
    assert np.ptp(r) > 5e-3


def test_the_recorded_tips_are_the_recorded_angles_through_the_arms_kinematics(recorded):
    from conftest import TwoLinkHand

    hand = TwoLinkHand()
    _config, path, res = recorded
    data = read_columns(path, ["/robot/q/joint_A", "/robot/q/joint_B", "/robot/q_meas/joint_A",
                               "/robot/q_meas/joint_B", "/tip/tip.x/true", "/tip/tip.x/measured",
                               "/error/tip.x"])
    q = np.stack([data["/robot/q/joint_A"][1], data["/robot/q/joint_B"][1]], axis=1)
    q_meas = np.stack([data["/robot/q_meas/joint_A"][1], data["/robot/q_meas/joint_B"][1]], axis=1)
    assert q.shape == (res.t.size, 2)
    true = np.array([hand.tip_x(qk) for qk in q])
    measured = np.array([hand.tip_x(qk) for qk in q_meas])
    np.testing.assert_allclose(data["/tip/tip.x/true"][1], true, rtol=0, atol=1e-9)
    np.testing.assert_allclose(data["/tip/tip.x/measured"][1], measured, rtol=0, atol=1e-9)
    assert np.abs(true - measured).max() > 1e-6  # the encoder quantises: the two differ
    ref = quintic(data["/error/tip.x"][0], REF["start"], REF["stop"], REF["move_time"])
    np.testing.assert_allclose(data["/error/tip.x"][1], 1e3 * (ref - true), rtol=0, atol=1e-8)


def test_rerun_verifies_the_recording(recorded):
    """Rerun's own checker, run as the module next to this interpreter (not from PATH)."""
    _config, path, _res = recorded
    proc = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(path)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_the_recorded_true_future_strips_are_the_quintic_ahead_of_each_snapshot(recorded):
    """horizon/<output>/true_future: at each snapshot k (every record.horizon_every steps)
    one strip of Np points, x the time ahead (1 .. Np) Ts [ms], y -(r(t_k + i Ts) - r(t_k))
    [mm] (2D views point y down), read back with Rerun's own chunk reader, against the
    quintic by hand."""
    from rerun.chunk import RrdReader

    config, path, res = recorded
    Np, ts = config.mpc.Np, config.ts
    rows = []
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path == "/horizon/tip.x/true_future" and not chunk.is_static:
            batch = chunk.to_record_batch()
            t = np.asarray(batch.column(batch.schema.names.index("time")).cast("int64")) * 1e-9
            strips = batch.column(batch.schema.names.index("LineStrips2D:strips")).to_pylist()
            rows += list(zip(t, strips))
    every = config.record.horizon_every
    assert [round(t / ts) for t, _ in sorted(rows)] == list(range(0, res.t.size, every))
    for t, strip in rows:
        (points,) = strip  # one strip per snapshot
        xy = np.array(points)
        assert xy.shape == (Np, 2)
        ahead = np.arange(1, Np + 1) * ts
        np.testing.assert_allclose(xy[:, 0], ahead * 1e3, rtol=1e-6)
        r_now = quintic(t, REF["start"], REF["stop"], REF["move_time"])
        expected = -1e3 * (quintic(t + ahead, REF["start"], REF["stop"], REF["move_time"]) - r_now)
        np.testing.assert_allclose(xy[:, 1], expected, rtol=0, atol=1e-4)  # float32 points [mm]
