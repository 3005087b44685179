"""The readable report of benchmarks/run.py: the figure table per section and its notes.
"""

from __future__ import annotations


from harness import med


def fmt_ratio(f: dict) -> tuple[str, str]:
    def one(v):
        if v is None:
            return "-"
        if f["unit"] in ("N m",):
            return f"{v:.2e}"
        if f["unit"] == "fraction":
            return f"{100 * v:+.1f} %"
        if f["unit"] == "a":
            return f"{v:+.2f}"
        return f"{v:.3g}" + ("x" if f["unit"] == "x" else "")

    return one(f["value"]), one(f["p99"])


SECTIONS = [
    ("step", "1. Control step: twolink, erd, Np=110, Nc=1, input box (replayed closed loop)"),
    ("bench2", "2. Output-band QP: bench2, Nc=10, band rows on every horizon step"),
    ("box", "   QP solvers: the input-box QP (erd, Nc=10, saturating) and bench2 by [mpc] solver"),
    ("loop", "3a. Closed-loop step against its pin.aba calls (recording off)"),
    ("study", "3. Study throughput: twolink, quintic 2.5 s, erd, nonlinear plant"),
    ("integrator", "3b. Plant integrators against a converged reference (paper_fig2, a 32-link chain)"),
    ("scaling", "4. Scaling"),
    ("sweep", "   Sweep (mbctl.sweep on a Dask LocalCluster)"),
    ("startup", "5. Start-up (whole processes, median)"),
    ("peers", "6. Peers on the paper's step: qpmpc + DAQP, do-mpc (same x(k), r_J(k), u(k-1))"),
    ("tune", "7. Tune: the linear pre-screen, and mbctl tune's wall (whole processes)"),
    ("nmpc", "8. Nonlinear MPC: one nmpc step (paper_nmpc, RTI) against erd's, and Crocoddyl"),
]


def render(report: dict) -> str:
    M = report["machine"]
    lines = [
        f"mbctl benchmarks ({'QUICK: sizes too small to mean anything' if report['quick'] else 'full run'})",
        f"  cpu_count = {M['cpu_count']}, load average {M['loadavg_start']} -> {M['loadavg_end']}, "
        f"Python {M['python']}, numpy {M['numpy']}, pinocchio {M['pinocchio']}, proxsuite {M['proxsuite']}, "
        f"cvxpy {M['cvxpy']}, osqp {M['osqp']}; mbctl at {M.get('git', '?')}",
        "  every figure is a ratio of times measured side by side in this run; [absolute times] are for scale only",
        f"  total benchmark wall time {report['wall_s']:.1f} s",
        "",
    ]
    rule = report.get("rule")
    if rule and rule["figures"]:
        lines.append(f"  rule: {rule['condition']}{' (CPU burner on)' if rule['burner'] else ''}: "
                     + ("holds" if rule["holds"] else "does NOT hold in this run"))
        for k, r in rule["figures"].items():
            load = "-" if r["load1"] is None else f"{r['load1'][0]:.1f}-{r['load1'][1]:.1f}"
            lines.append(f"    {k:<40s} {r['value']:.3g} ({r['target']}, met: {r['met']}) at load {load}")
        lines.append("")
    figs = report["figures"]
    head = f"  {'figure':<44s}{'median':>11s}{'p99':>11s}{'target':>11s}{'met':>6s}"
    for key, title in SECTIONS:
        if (key == "sweep" and "scaling" not in report["details"]) or (
            key == "box" and "solvers" not in report["details"]) or (
            key not in ("sweep", "box") and key not in report["details"]
        ):
            continue
        rows = [(k, f) for k, f in figs.items() if k.split(".")[0] == key]
        lines.append(title)
        if key == "peers" and not report["details"]["peers"].get("available"):
            lines.append(f"  {report['details']['peers']['note']}")
            lines.append("")
            continue
        if key == "sweep" and not rows:
            lines.append("  sweep wall time vs workers: not available")
            lines.append("")
            continue
        lines.append(head)
        for k, f in rows:
            a, b = fmt_ratio(f)
            met = "-" if f["met"] is None else ("yes" if f["met"] else "NO")
            if f.get("status") == "not measurable":
                a, met = "not measurable", "n/m"
            extra = ""
            if f.get("reps"):
                extra = (f"   [{f['reps']} passes, spread {f['spread']:.2f}, load {f['load1'][0]:.1f}-"
                         f"{f['load1'][1]:.1f}]")
            if f.get("status") == "not measurable":
                extra = f"   [{f['reason']}]"
            lines.append(f"  {k.split('.', 1)[1]:<44s}{a:>11s}{b:>11s}{(f['target'] or '-'):>11s}{met:>6s}{extra}")
        lines += _section_notes(key, report["details"])
        lines.append("")
    if report["details"].get("micro"):
        lines.append("Statement costs (--profile), median us per call, each timed alone:")
        for k, v in report["details"]["micro"].items():
            lines.append(f"  {k:<58s}{v:8.2f}")
        lines.append("")
    lines.append("Figures: " + ", ".join(figs))
    return "\n".join(lines)


def _section_notes(key: str, D: dict) -> list[str]:
    out = []
    if key == "step":
        d = D["step"]
        out.append(
            f"  [ctrl.step {d['ctrl_step']['median_us']:.2f} us (p99 {d['ctrl_step']['p99_us']:.2f}), "
            f"limit {d['limit']['median_us']:.2f} us (p99 {d['limit']['p99_us']:.2f}), "
            f"fast_path=False {d['ctrl_step_no_fast_path']['median_us']:.2f} us; "
            f"timer {d['timer_overhead']['median_us']:.3f} us]")
        out.append(
            f"  {d['steps']} steps x {d['reps']} reps; fast path taken on {100 * d['fast_path_fraction']:.1f} % of steps; "
            f"ProxSuite fixed cost ~{d['proxsuite_fixed_overhead_us']:.1f} us/step; "
            f"|du limit - du ctrl| <= {d['du_limit_vs_ctrl_max_abs_Nm']:.1e} N m, "
            f"|du no-fast - du fast| <= {d['du_no_fast_path_vs_fast_max_abs_Nm']:.1e} N m")
    elif key == "bench2":
        d = D["bench2"]
        out.append(
            f"  QP {d['qp']['variables']} variables x {d['qp']['constraints']} constraints "
            f"({d['qp']['band_rows']} band rows; {d['band_config']}); window: steps 0..{d['window_steps'] - 1} of the erd run "
            f"x {d['reps']} reps, cvxpy on the first {d['cvxpy_steps']}")
        out.append(
            f"  [mbctl {d['mbctl_step']['median_us']:.0f} us (p99 {d['mbctl_step']['p99_us']:.0f}), "
            f"bare ProxSuite {d['bare_proxsuite']['median_us']:.0f} us (p99 {d['bare_proxsuite']['p99_us']:.0f}), "
            f"cold {d['bare_proxsuite_cold']['median_us']:.0f} us, cvxpy {d['cvxpy']['median_us']:.0f} us "
            f"(of which OSQP {d['cvxpy_osqp_solve_time']['median_us']:.0f} us) vs mbctl "
            f"{d['mbctl_step_on_cvxpy_steps']['median_us']:.0f} us on those steps]")
        it = d["iterations_mean"]
        out.append(
            f"  [bare call started like MPCController.reset: {d['bare_proxsuite_started_like_mbctl']['median_us']:.0f} us; "
            f"mbctl's ProxSuite initial_guess after reset: {d['mbctl_effective_initial_guess']}]")
        out.append(
            f"  [mbctl's own cost around the solver: step with ProxSuite stubbed out "
            f"{d['mbctl_step_solver_stubbed']['median_us']:.1f} us; mbctl step - same bare call, paired per step: "
            f"{d['mbctl_overhead_over_bare_us']:.1f} us (median, {d['overhead_paired_steps']} steps)]")
        mx, mi = d["iterations_max"], d["iterations_median"]
        out.append(
            f"  iterations median: warm {mi['warm']:.0f}, cold {mi['cold']:.0f}, like mbctl {mi['like_mbctl']:.0f}, "
            f"row-scaled {mi['warm_row_scaled']:.0f}")
        out.append(
            f"  iterations mean (max): warm {it['warm']:.1f} ({mx['warm']}), cold {it['cold']:.1f} ({mx['cold']}), "
            f"mbctl {d['mbctl_iterations_mean']:.1f}, bare started like mbctl {it['like_mbctl']:.1f} "
            f"({mx['like_mbctl']}; identical to mbctl: {d['mbctl_iterations_equal_bare_started_like_mbctl']}); "
            f"mbctl: {d['mbctl_status']['qp_solved']} solved, {d['mbctl_status']['fallback']} fallbacks")
        out.append(
            f"  cvxpy status {d['cvxpy_status']}; {d['cvxpy_steps_within_tol']}/{d['cvxpy_steps']} steps within "
            f"{d['cvxpy_tol_Nm']:g} N m of mbctl; median |du diff| {d['cvxpy_du_median_diff_Nm']:.1e} N m "
            f"(OSQP at cvxpy's default tolerances)")
        w = d["row_scaled_what_if"]
        out.append(
            f"  what-if, band rows scaled to unit norm (bare ProxSuite): {it['warm_row_scaled']:.1f} iterations "
            f"mean (max {d['iterations_max']['warm_row_scaled']}), solved {d['solved_steps']['warm_row_scaled']}/"
            f"{d['window_steps']} (unscaled {d['solved_steps']['warm']}), time x{w['time_vs_unscaled_median']:.2f} "
            f"of unscaled (median), |du - mbctl| <= {w['du_max_diff_Nm']:.1e} N m")
    elif key == "loop":
        d = D["loop"]
        out.append(f"  [step {med(d['step_us']):.1f} us, floor {med(d['aba_floor_us']):.1f} us = "
                   f"{d['aba_calls_per_step']} x pin.aba {d['aba_us_per_call']:.2f} us; {d['steps']} steps x "
                   f"{d['reps']} reps, ratios {min(d['ratios']):.2f}..{max(d['ratios']):.2f}; fast path on "
                   f"{100 * d['fast_path_fraction']:.0f} % of steps]")
    elif key == "study":
        d = D["study"]
        out.append(
            f"  [{d['sim_s']:.2f} s simulated; wall off {med(d['wall_off_s']):.2f} s, on {med(d['wall_on_s']):.2f} s; "
            f"closed loop alone {med(d['closed_loop_s']):.2f} s]; {d['reps']} reps after a warm-up")
        p = d["profile"]
        out.append(f"  where the time goes ({p['tool']}, one recorded run, {p['wall_s']:.2f} s wall incl. "
                   f"profiler; pin.aba {p['aba_us_per_call']:.2f} us x {p['aba_calls']} calls):")
        out.append(f"    {'entry':<58s}{'s':>8s}{'share':>8s}{'us/step':>9s}  (profiled: the profiler inflates calls)")
        for r in p["rows"]:
            out.append(f"    {r['entry']:<58s}{r['s']:8.3f}{100 * r['share']:7.1f}%{r['us_per_step']:9.2f}")
        rs = d.get("recording_split") or {}
        if rs.get("available"):
            out.append(f"  written alone ({rs['reps']} reps): write_recording {rs['write_recording_s'] * 1e3:.0f} ms, "
                       f"save_npz {rs['save_npz_s'] * 1e3:.0f} ms, against simulate() {rs['simulate_s'] * 1e3:.0f} ms "
                       f"(recording = {100 * rs['recording_vs_simulate']:.0f} % of the simulation)")
        sp = d["loop_split"]
        out.append(f"  the loop's calls timed directly (no profiler; {sp['steps']} steps x {sp['reps']} reps, "
                   f"{sp['substeps']} RK4 substep(s)/period): mean {sp['sum_mean_us']:.1f} us/step =")
        for nm, v in sp["parts"].items():
            out.append(f"    {nm:<30s} mean {v['mean_us']:7.2f} us  median {v['median_us']:7.2f}  "
                       f"p99 {v['p99_us']:7.2f}  ({100 * v['share_of_sum']:.0f} %)")
    elif key == "scaling" and "Np" in D["scaling"]:
        d = D["scaling"]
        out.append("  Np    step median us   p99 us   vs first   fast path: share, median us   build s")
        for r in d["Np"]:
            out.append(f"  {r['Np']:<5d}{r['median_us']:>14.2f}{r['p99_us']:>9.2f}{r['vs_first']:>10.2f}x"
                       f"{100 * r['fast_path_fraction']:>14.1f} %{r['fast_path_median_us']:>10.2f}{r['build_s']:>12.3f}")
        out.append("  links  ctrl us  (vs 2)   plant us  (vs 2)  integrator x substeps (RK4 rule)  sensors us  step us")
        for r in d["links"]:
            out.append(f"  {r['links']:<6d}{r['ctrl']['median_us']:>8.2f}{r['ctrl_vs_first']:>7.2f}x"
                       f"{r['plant']['median_us']:>11.2f}{r['plant_vs_first']:>7.2f}x"
                       f"  {r['integrator']:>10s} x {r['substeps']:<3d} ({r['rk4_reference_substeps']:>4d})     "
                       f"{r['sensors']['median_us']:>10.2f}{r['step_us']:>9.2f}")
        out.append(f"  ({d['reps']} reps; chains replay an open-loop run of {d['chain_steps']} steps)")
        b = d.get("n32") or {}
        if b:
            out.append(f"  [chain{b['links']} study: {b['simulated_s']:.2f} simulated s in {b['wall_s']:.1f} s wall, "
                       f"exit {b['exit_code']}, statuses {b['statuses']}, e_max {b['e_max_mm']} mm; "
                       f"load {b['loadavg_start']} -> {b['loadavg_end']}]")
    elif key == "sweep":
        s = D["scaling"].get("sweep") or {}
        if s.get("available"):
            out.append(f"  [{s['cases']} cases: in process {s['in_process_s']:.2f} s, "
                       f"1 worker {s['wall_s']['1']:.2f} s, 2 workers {s['wall_s']['2']:.2f} s; "
                       f"ok rows {s['ok_rows']}]")
    elif key == "nmpc":
        d = D["nmpc"]
        out.append(f"  [{d['steps']} steps; p99 wall {d['nmpc_wall_p99_us']:.0f} us, CPU {d['nmpc_cpu_p99_us']:.0f} us; "
                   f"erd {d['erd_cpu_median_us']:.1f} us CPU]")
        out.append(f"  Crocoddyl: {d['crocoddyl']}")
    elif key == "peers":
        d = D["peers"]
        for name, label in (("qpmpc_daqp", "qpmpc + DAQP"), ("qpmpc_qpsolvers_daqp", "qpmpc + qpsolvers/DAQP"),
                            ("dompc", "do-mpc")):
            p = d[name]
            out.append(f"  [{label}: {p['peer_step']['median_us']:.1f} us a step against mbctl "
                       f"{p['mbctl_step']['median_us']:.2f} us; {p['steps']} steps x {p.get('reps', d['reps'])} reps; "
                       f"max |u - u_mbctl| {p['u_max_abs_diff_Nm']:.1e} N m]")
            if "split" in p:
                out.append(f"    timed apart: qpmpc's update {p['split']['qpmpc_update']['median_us']:.1f} us, "
                           f"the solve {p['split']['solve']['median_us']:.1f} us")
        if d.get("mbctl_compiled_step"):
            out.append(f"  [mbctl's compiled step (numba): {d['mbctl_compiled_step']['median_us']:.2f} us; its u "
                       f"within {d['mbctl_compiled_vs_step_max_abs_diff_Nm']:.1e} N m of ctrl.step's]")
        s = d["saturating_check"]
        out.append(f"  box |u| <= {s['u_max_Nm']:g} N m (agreement only): against the closed-form clip, "
                   f"qpmpc + DAQP {s['daqp']['qpmpc_daqp_vs_exact_Nm']:.1e} N m, do-mpc "
                   f"{s['daqp']['dompc_vs_exact_Nm']:.1e} N m, mbctl with proxsuite "
                   f"{s['proxsuite']['mbctl_vs_exact_Nm']:.1e} N m ({s['proxsuite']['mbctl_steps_off_exact_by_more_than_tol']}"
                   f"/{s['proxsuite']['qp_steps']} QP steps off by more than {d['tol_Nm']:g}), with daqp "
                   f"{s['daqp']['mbctl_vs_exact_Nm']:.1e} N m")
    elif key == "startup":
        d = D["startup"]
        out.append("  [" + ", ".join(f"{k}: {v:.2f} s" for k, v in d["median_s"].items()) + f"]; {d['reps']} reps")
    return out
