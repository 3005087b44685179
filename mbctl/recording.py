"""Rerun recordings of a closed-loop run: one ``.rrd`` per controller.

Everything is logged in columns with ``send_columns`` on the ``time`` timeline (seconds),
so a recording costs little next to the simulation. Entity paths:

    robot/q/<joint>          true joint angle [rad]
    robot/q_meas/<joint>     encoder angle [rad]
    robot/v_est/<joint>      estimated joint speed [rad/s]
    tip/<output>/true        true output [m]
    tip/<output>/measured    output from the encoder angles [m]
    reference/<output>       reference r(k) [m]
    error/<output>           tracking error r - y [mm]
    ctrl/u_cmd/<i>           commanded torque [N m]
    ctrl/tau/<i>             applied torque [N m]
    qp/solve_time            optimisation time per step [us]
    qp/iterations            ProxSuite iterations per step (0: exact fast path)
    arm/...                  the arm in 3D from its own URDF (rerun.urdf), animated by q
    world/tip                the true tip (a point, with a trail in the 3D view)
    world/reference          the reference point (the tip with its outputs replaced by r)
    world/tip_path           the whole tip path (static)
    horizon/<output>/reference   r_J over the horizon at step k
    horizon/<output>/predicted   the MPC's predicted output Y = F x + Phi dU
    horizon/<output>/true_future the true future reference r(k+1..k+Np)
                                 (2D strips: x = time ahead [ms], y = value - r(k) [mm],
                                 drawn with up positive)

A default blueprint lays out the 3D view, tip vs reference, error, torque, QP time and
the horizon view.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mbctl.errors import ConfigError
from mbctl.trajectories import make_trajectory

APPLICATION_ID = "mbctl"


def _series(rec, path: str, times, values, name: str) -> None:
    """One scalar series; ``times`` is the shared [TimeColumn] of the run."""
    import rerun as rr

    rec.log(path, rr.SeriesLines(names=name), static=True)
    rec.send_columns(
        path,
        indexes=times,
        columns=rr.Scalars.columns(scalars=np.ascontiguousarray(values, dtype=float)),
    )


def blueprint(res):
    """The default layout: 3D arm | tip & reference, error, torque, QP time | horizon."""
    import rerun.blueprint as rrb

    trail = rrb.VisibleTimeRange(
        "time", start=rrb.TimeRangeBoundary.cursor_relative(seconds=-0.5), end=rrb.TimeRangeBoundary.cursor_relative()
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="arm", origin="/", contents=["/arm/**", "/world/**"],
                                  overrides={"/world/tip": rrb.VisibleTimeRanges([trail])}),
                rrb.Spatial2DView(name="horizon: x time ahead [ms], up: value - r(k) [mm]", origin="/horizon"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="tip vs reference [m]", contents=["/tip/**", "/reference/**"]),
                rrb.TimeSeriesView(name="tracking error [mm]", origin="/error"),
                rrb.TimeSeriesView(name="torque [N m]", origin="/ctrl"),
                rrb.TimeSeriesView(name="QP solve time [us]", contents=["/qp/solve_time"]),
            ),
            column_shares=[1, 1],
        ),
        collapse_panels=True,
    )


def write_recording(res, path: Path, config=None, robot=None) -> Path:
    """Write the run ``res`` (a ``RunResult``) to the ``.rrd`` file ``path``.

    config (a StudyConfig) gives the study name, the reference (for the true future in
    the horizon view) and the 3D options; robot (a Robot) gives the URDF for the 3D arm.
    """
    import rerun as rr

    study = getattr(config, "name", "study")
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"{study}-{res.name}", send_properties=False)
    rec.save(str(path), default_blueprint=blueprint(res))
    t = [rr.TimeColumn("time", duration=res.t)]  # built once, shared by every series
    for j, joint in enumerate(res.joint_names):
        _series(rec, f"robot/q/{joint}", t, res.q[:, j], f"q {joint} [rad]")
        _series(rec, f"robot/q_meas/{joint}", t, res.q_meas[:, j], f"q_meas {joint} [rad]")
        _series(rec, f"robot/v_est/{joint}", t, res.v_est[:, j], f"v_est {joint} [rad/s]")
    for j, label in enumerate(res.output_labels):
        _series(rec, f"tip/{label}/true", t, res.y[:, j], f"{label} true [m]")
        _series(rec, f"tip/{label}/measured", t, res.y_meas[:, j], f"{label} measured [m]")
        _series(rec, f"reference/{label}", t, res.r[:, j], f"r {label} [m]")
        _series(rec, f"error/{label}", t, 1e3 * (res.r[:, j] - res.y[:, j]), f"e {label} [mm]")
    for i in range(res.u_cmd.shape[1]):
        _series(rec, f"ctrl/u_cmd/{i}", t, res.u_cmd[:, i], f"u_cmd {i} [N m]")
        _series(rec, f"ctrl/tau/{i}", t, res.tau[:, i], f"tau {i} [N m]")
    _series(rec, "qp/solve_time", t, res.log.solve_us, "solve time [us]")
    _series(rec, "qp/iterations", t, res.log.iterations, "iterations")
    record = getattr(config, "record", None)
    if robot is not None:
        _log_arm(rec, res, robot, getattr(record, "arm_every", 10))
    if res.log.horizon_every:
        _log_horizon(rec, res, config)
    rec.flush()
    rec.disconnect()
    return path


def _log_arm(rec, res, robot, every: int) -> None:
    """The arm from its URDF, animated by the true joint angles, plus tip and reference."""
    import rerun as rr
    from rerun.urdf import UrdfTree

    tree = UrdfTree.from_file_path(str(robot.urdf_path), entity_path_prefix="arm")
    tree.log_urdf_to_recording(rec)
    idx = np.arange(0, res.t.size, every)
    times = [rr.TimeColumn("time", duration=res.t[idx])]
    for j, name in enumerate(res.joint_names):
        joint = tree.get_joint_by_name(name)
        if joint is None:
            continue
        rec.send_columns(f"arm/joint_state/{name}", indexes=times,
                         columns=joint.compute_transform_columns(res.q[idx, j], clamp=False))
    # world positions of the first output frame, true and with the reference substituted
    tip = robot.frame_positions(res.q[idx], robot.output_frame_ids[0])
    ref = tip.copy()
    for j, axis in enumerate(robot.output_axes):
        ref[:, axis] = res.r[idx, j]
    root = tree.root_link().name  # express the markers in the arm's base frame
    for entity in ("world/tip_path", "world/tip", "world/reference"):
        rec.log(entity, rr.CoordinateFrame(root), static=True)
    rec.log("world/tip_path", rr.LineStrips3D([tip], colors=[[120, 120, 120]], radii=0.0008), static=True)
    rec.log("world/tip", rr.Points3D.from_fields(colors=[[230, 90, 30]], radii=0.006), static=True)
    rec.send_columns("world/tip", indexes=times,
                     columns=rr.Points3D.columns(positions=tip).partition(np.ones(idx.size, int)))
    rec.log("world/reference", rr.Points3D.from_fields(colors=[[40, 160, 60]], radii=0.008), static=True)
    rec.send_columns("world/reference", indexes=times,
                     columns=rr.Points3D.columns(positions=ref).partition(np.ones(idx.size, int)))


def _log_horizon(rec, res, config) -> None:
    """Every few steps, the horizon as the controller saw it: r_J, predicted Y, true r."""
    import rerun as rr

    log = res.log
    every = log.horizon_every
    ks = np.arange(0, res.t.size, every)[: log.horizon_ref.shape[0]]
    n_out = res.r.shape[1]
    Np = log.horizon_ref.shape[1] // n_out
    ts = res.t[1] - res.t[0]
    ahead_ms = np.arange(1, Np + 1) * ts * 1e3
    future = None
    if config is not None:
        traj = make_trajectory(config.reference)
        future = traj.sample(np.arange(res.t.size + Np + 1) * ts)[0]
    colors = {"reference": [40, 160, 60], "predicted": [230, 90, 30], "true_future": [150, 150, 150]}
    for j, label in enumerate(res.output_labels):
        series = {
            "reference": log.horizon_ref[:, j::n_out],
            "predicted": log.horizon_pred[:, j::n_out],
        }
        if future is not None:  # rows k + 1 .. k + Np of the sampled reference, for each snapshot k
            series["true_future"] = future[ks[:, None] + np.arange(1, Np + 1)[None, :], j]
        for name, values in series.items():
            path = f"horizon/{label}/{name}"
            # relative to the reference now, in mm, and negated: 2D views point y down
            rel = -1e3 * (values - res.r[ks, j][:, None])
            strips = np.stack([np.broadcast_to(ahead_ms, values.shape), rel], axis=-1)  # (snapshots, Np, 2)
            rec.log(path, rr.LineStrips2D.from_fields(colors=[colors[name]], radii=0.4), static=True)
            # one strip per snapshot; the array as a whole takes rerun's numpy path (a list
            # of strips is converted strip by strip)
            rec.send_columns(
                path,
                indexes=[rr.TimeColumn("time", duration=res.t[ks])],
                columns=rr.LineStrips2D.columns(strips=np.ascontiguousarray(strips)),
            )


def read_scalars(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Entity path -> (time [s], values) of every scalar series in an ``.rrd`` file."""
    from rerun.chunk import RrdReader

    parts: dict[str, list] = {}
    for chunk in RrdReader(str(path)).stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "Scalars:scalars" not in names or "time" not in names:
            continue
        t = np.asarray(batch.column(names.index("time")).cast("int64")) * 1e-9
        v = np.asarray(batch.column(names.index("Scalars:scalars")).flatten())
        parts.setdefault(chunk.entity_path, []).append((t, v))
    out = {}
    for entity, pieces in parts.items():
        t = np.concatenate([p[0] for p in pieces])
        v = np.concatenate([p[1] for p in pieces])
        order = np.argsort(t, kind="stable")
        out[entity] = (t[order], v[order])
    return out


def read_entities(path: Path) -> dict[str, int]:
    """Entity path -> number of temporal rows (static rows not counted) in an ``.rrd``."""
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream():
        rows.setdefault(chunk.entity_path, 0)
        if not chunk.is_static:
            rows[chunk.entity_path] += chunk.num_rows
    return rows


def has_blueprint(path: Path) -> bool:
    """True if the ``.rrd`` carries a default blueprint."""
    from rerun.chunk import RrdReader

    return bool(RrdReader(str(path)).blueprints())


def check_recording(path: Path) -> None:
    """Refuse, with one line naming the file, an ``.rrd`` that is not a whole Rerun
    recording (a foreign file, a truncated one): every chunk is read, as a viewer would."""
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # "no footer/manifest": a truncated recording
            from rerun.chunk import RrdReader

            for _chunk in RrdReader(str(path)).stream():
                pass
    except Exception as exc:  # noqa: BLE001 - RuntimeError from the reader, a RerunWarning, OSError
        why = " ".join(str(exc).split()).replace(f" at {path}", "")
        if "footer" in why or "manifest" in why:
            why = "it is truncated (no footer): the run that wrote it did not finish"
        raise ConfigError(f"{path}: not a readable Rerun recording ({why})") from None
