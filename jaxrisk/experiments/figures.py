"""Every figure of the project, drawn from configs, demonstrations and result files: the scenario
(road, vehicles, demonstration bundles), the risk-bound sweep (paper Fig. 5), single trials, the
planning-time profile (Fig. 7) and the refinement report."""

from __future__ import annotations

from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from ..config import ScenarioConfig  # noqa: E402
from ..world.demos import Demonstrations  # noqa: E402
from ..world.scenario import Scenario  # noqa: E402

CONTROL_LOOP_MS = 200.0
PAPER_MS = {  # the paper's Fig. 7 (ms), H = 1..4
    1: (2.0, 11.6, 40.1, 77.2),
    2: (4.6, 48.4, 267.3, 991.1),
    3: (18.1, 196.0, 2565.8, 35962.3),
}

# Paper, Fig. 5 (left turn): success rate (%) and completion time (s) against the risk bound.
PAPER_FIG5 = {"risk_bound": [0.0001, 0.001, 0.01, 0.1, 0.5, 0.99],
              "success_pct": [100.0, 100.0, 99.5, 99.1, 97.8, 53.0],
              "completion_s": [8.87, 8.64, 8.51, 8.33, 7.34, 5.28]}

COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown")


def draw_road(ax, cfg: ScenarioConfig, extent: float) -> None:
    w = cfg.world.lane_width_m
    grey = dict(color="0.85", zorder=0)
    if cfg.kind == "left_turn":
        ax.add_patch(Rectangle((-w, -extent), 2 * w, 2 * extent, **grey))
        ax.add_patch(Rectangle((-extent, -w), 2 * extent, 2 * w, **grey))
        s = cfg.left_turn.stop_line_m
        for xs, ys in (([0, w], [-s, -s]), ([-w, 0], [s, s]), ([-s, -s], [-w, 0]), ([s, s], [0, w])):
            ax.plot(xs, ys, color="k", lw=2, zorder=1)
        ax.plot([0, 0], [-extent, -w], "--", color="w", lw=1)
        ax.plot([0, 0], [w, extent], "--", color="w", lw=1)
    else:
        g = cfg.lane_change
        ax.add_patch(Rectangle((-20, -0.5 * w), g.road_length_m + 40, g.num_lanes * w, **grey))
        for k in range(1, g.num_lanes):
            ax.plot([-20, g.road_length_m + 20], [(k - 0.5) * w] * 2, "--", color="w", lw=1)
        ax.axvline(g.road_length_m, color="k", lw=2, label="ego goal")


def plot_scenario(cfg: ScenarioConfig, demos: Demonstrations, out: str | Path, seed: int = 0,
                  per_maneuver: int = 30) -> None:
    sc = Scenario(cfg)
    state = sc.reset(jax.random.PRNGKey(seed))
    pos = np.asarray(sc.positions(state))
    if cfg.kind == "left_turn":
        fig, (ax, ax_t) = plt.subplots(1, 2, figsize=(13, 6.5), gridspec_kw={"width_ratios": [1, 1.1]})
        extent = 45.0
        ax.set_xlim(-30, 20)
        ax.set_ylim(-20, extent)
    else:
        fig, (ax, ax_t) = plt.subplots(2, 1, figsize=(12, 7), gridspec_kw={"height_ratios": [1, 1.4]})
        extent = 0.0
        ax.set_xlim(-20, 120)
    draw_road(ax, cfg, extent)
    for m, name in enumerate(demos.maneuver_names):
        for k, traj in enumerate(demos.of(m)[:per_maneuver]):
            ax.plot(traj[:, 0], traj[:, 1], color=COLOURS[m], lw=0.8, alpha=0.5,
                    label=f"agent demonstrations: {name}" if k == 0 else None)
    ego_path = np.asarray(sc.ego_rollout(state, jax.numpy.full((2,), len(cfg.ego.actions) - 1), 12)[0])
    if cfg.kind == "left_turn":
        ax.plot(ego_path[:, 0], ego_path[:, 1], "k:", lw=1.5, label="ego nominal 'turn'")
    L, W = cfg.world.vehicle_length_m, cfg.world.vehicle_width_m
    headings = [np.pi / 2, -np.pi / 2] if cfg.kind == "left_turn" else [0.0] * len(pos)
    for i, p in enumerate(pos):
        if i > 0 and not bool(state.mask[i]):
            continue
        h = headings[min(i, len(headings) - 1)]
        dx, dy = (W, L) if abs(np.sin(h)) > 0.5 else (L, W)
        ax.add_patch(Rectangle((p[0] - dx / 2, p[1] - dy / 2), dx, dy, color="gold" if i == 0 else "red",
                               ec="k", zorder=3, label=("ego" if i == 0 else "agent at reset") if i < 2 else None))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{cfg.name}: road, vehicles at reset (seed {seed}), demonstrations")
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0) if cfg.kind == "lane_change" else None, fontsize=8)
    # The bundles overlap on the road; their time profiles show how the maneuvers differ.
    for m, name in enumerate(demos.maneuver_names):
        for k, traj in enumerate(demos.of(m)[:per_maneuver]):
            t = np.arange(len(traj)) * demos.control_period
            y = np.linalg.norm(traj - traj[0], axis=1) if cfg.kind == "left_turn" else traj[:, 1] - traj[0, 1]
            ax_t.plot(t, y, color=COLOURS[m], lw=0.8, alpha=0.5, label=name if k == 0 else None)
    ax_t.set_xlabel("time since the demonstration began [s]")
    ax_t.set_ylabel("distance travelled [m]" if cfg.kind == "left_turn" else "lateral displacement [m]")
    ax_t.set_title(f"{per_maneuver} demonstrations per maneuver (varying length and shape)")
    ax_t.grid(alpha=0.3)
    ax_t.legend(fontsize=8)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)


def plot_risk_sweep(sweep: dict, out: str | Path) -> None:
    """Success, completion time and near-collision rate against the risk bound; the paper's
    Fig. 5 (``sweep["paper_fig5"]``, the left turn's) is drawn beside when the sweep carries it."""
    rows = sweep["rows"]
    paper = sweep.get("paper_fig5")
    bounds = np.array([r["risk_bound"] for r in rows])
    fig, (ax_s, ax_t, ax_c) = plt.subplots(1, 3, figsize=(15, 4.4))
    succ = np.array([100 * r["success_rate"] for r in rows])
    ci = np.array([[100 * c for c in r["success_ci95"]] for r in rows])
    ax_s.errorbar(bounds, succ, yerr=[succ - ci[:, 0], ci[:, 1] - succ], fmt="o-", capsize=3, label="jaxrisk (95 % CI)")
    if paper:
        ax_s.plot(paper["risk_bound"], paper["success_pct"], "k:s", label="paper Fig. 5")
    ax_s.set_ylabel("success rate [%]")
    t = [r["completion_time_s"] for r in rows]
    mean = np.array([x["mean"] if x["mean"] is not None else np.nan for x in t])
    lo = np.array([x["ci95"][0] if x["ci95"] else np.nan for x in t])
    hi = np.array([x["ci95"][1] if x["ci95"] else np.nan for x in t])
    ax_t.errorbar(bounds, mean, yerr=[mean - lo, hi - mean], fmt="o-", capsize=3, label="jaxrisk (95 % CI of mean)")
    if paper:
        ax_t.plot(paper["risk_bound"], paper["completion_s"], "k:s", label="paper Fig. 5")
    ax_t.set_ylabel("completion time of successful trials [s]")
    col = np.array([r["collision_rate"] for r in rows])
    cci = np.array(([r["collision_ci95"] for r in rows]))
    claim = np.array([r["claimed_exec_risk"]["chained_trial_mean"] for r in rows])
    first = np.array([r["claimed_exec_risk"]["first_step_mean"] for r in rows])
    ax_c.errorbar(bounds, np.maximum(col, 1e-5), yerr=[np.maximum(col, 1e-5) - np.maximum(cci[:, 0], 1e-5),
                                                       cci[:, 1] - np.maximum(col, 1e-5)],
                  fmt="o-", capsize=3, label="observed near-collision rate (95 % CI)")
    ax_c.plot(bounds, np.maximum(claim, 1e-5), "^--", label="claimed: chained execution risk per trial")
    ax_c.plot(bounds, np.maximum(first, 1e-5), "v--", label="claimed: execution risk at the first step")
    ax_c.plot(bounds, bounds, color="0.6", lw=1, label="risk bound")
    ax_c.set_yscale("log")
    ax_c.set_ylabel("probability (floored at 1e-5 for the log scale)")
    for ax in (ax_s, ax_t, ax_c):
        ax.set_xscale("log")
        ax.set_xlabel("risk bound Δ")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle(f"{sweep['scenario']}: planner 'ours' against the risk bound, {rows[0]['trials']} trials per Δ")
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)


def plot_trial(cfg, data: dict, trial: int, label: str, out: str | Path) -> None:
    """Paths of all vehicles, the ego's decisions over time and the recognised maneuvers."""
    live = data.action[trial] >= 0
    steps = int(live.sum())
    pos = data.positions[trial, : steps + 1]
    dt = cfg.world.control_period_s
    t = np.arange(steps) * dt
    fig = plt.figure(figsize=(13, 7))
    grid = fig.add_gridspec(2, 2, width_ratios=[1.1, 1])
    ax = fig.add_subplot(grid[:, 0])
    if cfg.kind == "left_turn":
        draw_road(ax, cfg, 45.0)
        ax.set_xlim(-25, 15)
        ax.set_ylim(-20, 45)
    else:
        draw_road(ax, cfg, 0.0)
        ax.set_xlim(pos[..., 0].min() - 5, pos[..., 0].max() + 5)
    for v in range(pos.shape[1]):
        if v > 0 and not data.agent_mask[trial, v - 1]:
            continue
        name = "ego" if v == 0 else f"agent {v} ({cfg.agents.maneuvers[data.agent_maneuver[trial, v - 1]]})"
        sc = ax.scatter(pos[:, v, 0], pos[:, v, 1], c=np.arange(len(pos)) * dt, cmap="viridis", s=8,
                        marker="o" if v == 0 else "s")
        ax.plot(pos[:, v, 0], pos[:, v, 1], color="gold" if v == 0 else "red", lw=1, label=name)
    fig.colorbar(sc, ax=ax, label="time [s]", shrink=0.6)
    ax.set_aspect("equal" if cfg.kind == "left_turn" else "auto")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=8, loc="upper left")
    outcome = ("success", "near collision", "timeout")[data.outcome[trial]]
    ax.set_title(f"{cfg.name}, {label}, trial {trial}: {outcome}")
    ax_a = fig.add_subplot(grid[0, 1])
    acts = data.action[trial, :steps]
    ax_a.step(t, acts, where="post", color="k")
    fallback = ~data.feasible[trial, :steps]
    ax_a.scatter(t[fallback], acts[fallback], color="red", zorder=3, label="fallback (no policy within Δ)")
    ax_a.set_yticks(range(len(cfg.ego.actions)), cfg.ego.actions)
    ax_a.set_xlabel("time [s]")
    ax_a.set_title("ego decision at each control period")
    er = data.exec_risk[trial, :steps]
    if np.isfinite(er).any():
        ax_r = ax_a.twinx()
        ax_r.semilogy(t, np.maximum(er, 1e-7), color="tab:red", alpha=0.5, lw=1)
        ax_r.set_ylabel("claimed execution risk", color="tab:red")
    if fallback.any():
        ax_a.legend(fontsize=8)
    ax_p = fig.add_subplot(grid[1, 1])
    probs = data.maneuver_probs[trial, :steps]
    for j in range(probs.shape[1]):
        if not data.agent_mask[trial, j]:
            continue
        for m, name in enumerate(cfg.agents.maneuvers):
            ax_p.plot(t, probs[:, j, m], color=COLOURS[m], ls=("-", "--", ":", "-.")[j % 4],
                      label=f"agent {j + 1}: {name}")
    flagged = getattr(data, "flagged", None)
    title = "maneuver probabilities the planner used"
    if flagged is not None and flagged[trial, :steps].any():
        for j in range(flagged.shape[2]):
            f = flagged[trial, :steps, j] & data.agent_mask[trial, j]
            if f.any():  # model mismatch: the agent's prediction carried the safe response
                ax_p.scatter(t[f], np.full(f.sum(), 1.0 + 0.04 * (j + 1)), marker="|", s=60, color="crimson",
                             label=f"agent {j + 1}: flagged (model mismatch)")
        title += "; | = agent flagged by the mismatch signal"
    ax_p.set_ylim(-0.05, 1.05 + 0.04 * (probs.shape[1] + 1))
    ax_p.set_xlabel("time [s]")
    ax_p.set_ylabel("probability")
    ax_p.set_title(title, fontsize=9)
    ax_p.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def animate_trial(cfg, data: dict, trial: int, label: str, out: str | Path, every: int = 2) -> None:
    """Animated GIF of one trial: vehicles moving, with the time, the ego's action and the
    recognised maneuver probabilities of each agent in the title (every ``every``-th control
    period, at real time)."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    steps = int((data.action[trial] >= 0).sum())
    pos = data.positions[trial, : steps + 1]
    dt = cfg.world.control_period_s
    agents = [v for v in range(1, pos.shape[1]) if data.agent_mask[trial, v - 1]]
    fig, ax = plt.subplots(figsize=(8, 6) if cfg.kind == "left_turn" else (11, 3.5))
    if cfg.kind == "left_turn":
        draw_road(ax, cfg, 45.0)
        ax.set_xlim(-25, 15)
        ax.set_ylim(-20, 45)
        ax.set_aspect("equal")
    else:
        draw_road(ax, cfg, 0.0)
    ego = ax.scatter([], [], s=60, color="gold", edgecolor="k", zorder=4, label="ego")
    others = ax.scatter([], [], s=60, color="red", edgecolor="k", marker="s", zorder=4, label="agents")
    ax.legend(fontsize=8, loc="upper left")

    def frame(k):
        ego.set_offsets(pos[k, :1])
        others.set_offsets(pos[k, agents])
        if cfg.kind != "left_turn":
            ax.set_xlim(pos[k, 0, 0] - 30, pos[k, 0, 0] + 60)
        j = min(k, steps - 1)
        act = cfg.ego.actions[data.action[trial, j]]
        probs = "; ".join(
            f"a{v}: " + " ".join(f"{m[:6]} {data.maneuver_probs[trial, j, v - 1, i]:.2f}"
                                 for i, m in enumerate(cfg.agents.maneuvers)) for v in agents)
        ax.set_title(f"{cfg.name}, {label}, trial {trial}, t = {k * dt:.1f} s, ego: {act}\n{probs}", fontsize=8)
        return ego, others

    anim = FuncAnimation(fig, frame, frames=range(0, steps + 1, every))
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    anim.save(out, writer=PillowWriter(fps=max(1, round(1 / (dt * every)))))
    plt.close(fig)


def plot_profile(records: list[dict], path) -> None:
    """Log-scale median plan time against horizon, one line per number of agents (p95 as
    whiskers), over-budget cells as open triangles at the budget, the paper's Fig. 7 dotted,
    and the 200 ms period of a 5 Hz loop dashed."""
    fig, ax = plt.subplots(figsize=(7.0, 4.8))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    counts = sorted({r["agents"] for r in records} | set(PAPER_MS))
    color = {n: colors[k % len(colors)] for k, n in enumerate(counts)}
    over_label = True
    for n in sorted({r["agents"] for r in records}):
        rows = sorted((r for r in records if r["agents"] == n), key=lambda r: r["horizon"])
        ok = [r for r in rows if r["status"] == "ok"]
        if ok:
            h = [r["horizon"] for r in ok]
            med = np.array([r["median_ms"] for r in ok])
            p95 = np.array([r["p95_ms"] for r in ok])
            ax.errorbar(h, med, yerr=[np.zeros_like(med), p95 - med], color=color[n], marker="o", capsize=3,
                        label=f"{n} agent{'s' * (n > 1)} (jaxrisk, median; bar: p95)")
        for r in rows:
            if r["status"] != "ok":
                ax.plot(r["horizon"], 1e3 * r["budget_s"], marker="^", mfc="none", color=color[n], ls="none",
                        label="over budget (drawn at the budget)" if over_label else None)
                over_label = False
    for n, times in PAPER_MS.items():
        ax.plot(range(1, len(times) + 1), times, ls=":", color=color[n], marker=".",
                label=f"{n} agent{'s' * (n > 1)} (paper, Fig. 7)")
    ax.axhline(CONTROL_LOOP_MS, ls="--", color="k", lw=1, label="200 ms (5 Hz loop)")
    ax.set_yscale("log")
    ax.set_xlabel("planning horizon H (decision steps)")
    ax.set_ylabel("planning time per step (ms)")
    horizons = sorted({r["horizon"] for r in records} | {1, 2, 3, 4})
    ax.set_xticks(horizons)
    first = next((r for r in records if r["status"] == "ok"), records[0] if records else None)
    if first is not None:
        ax.set_title(f"Lane change, {first['distribution']} maneuvers: risk tables + {first['planner']} per plan\n"
                     f"({first['samples']} MC samples, \u03b5 = {first['epsilon']:g}, "
                     f"\u0394 = {first['risk_bound']:g}, {first['decision_clocks']} clocks per step)", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def plot_report(report: dict, path: Path) -> None:
    """figures/refine.png: validation curves, before/after bars, real accuracy against time."""
    sets = [(k, v) for k, v in report["datasets"].items()]
    fig, axes = plt.subplots(2, 4, figsize=(17, 8.2))
    for ax, (name, d) in zip(axes[0, :3], sets):
        r = d["refine"]
        ax.plot(np.arange(1, len(r["train_loss"]) + 1), r["train_loss"], color="0.75",
                lw=0.8, label="train (mini-batch)")
        ax.plot(r["eval_step"], r["val_loss"], "o-", ms=3, color="C0", label="validation")
        ax.axvline(r["best_step"], color="C3", ls="--", lw=1, label=f"best step {r['best_step']}")
        ax.set(title=f"{name}: objective", xlabel="optimizer step", ylabel="nats")
        ax.legend(fontsize=8)
    for ax in axes[0, len(sets):3]:
        ax.axis("off")
    ax = axes[0, 3]
    real = report.get("real_by_time")
    if real:
        for label, key, style in (("fitted tubes", "before", "o-"), ("refined", "after", "s-"),
                                  ("lateral-speed threshold", "threshold", "^--")):
            ax.plot(real["tau_s"], real[key], style, ms=4, label=label)
        ax.set(title="GPS trip 3: lane-change accuracy", xlabel="t - t_lc (s)",
               ylabel="accuracy", ylim=(0, 1.02))
        ax.legend(fontsize=8)
    else:
        ax.axis("off")
    panels = (("accuracy", "accuracy"), ("brier", "Brier score"),
              ("nll", "future NLL (nats / position)"), ("ade_m", "ADE (m)"))
    x = np.arange(len(sets))
    for ax, (key, title) in zip(axes[1], panels):
        before = [d["before"].get(key, np.nan) for _, d in sets]
        after = [d["after"].get(key, np.nan) for _, d in sets]
        ax.bar(x - 0.2, before, 0.4, label="fitted (Alg. 1)", color="C0")
        ax.bar(x + 0.2, after, 0.4, label="refined", color="C1")
        for xi, b, a in zip(x, before, after):
            ax.text(xi - 0.2, b, f"{b:.3g}", ha="center", va="bottom", fontsize=7)
            ax.text(xi + 0.2, a, f"{a:.3g}", ha="center", va="bottom", fontsize=7)
        if key == "ade_m":
            cv = [d["before"].get("cv_ade_m", np.nan) for _, d in sets]
            ax.scatter(x, cv, marker="_", s=900, linewidths=2, color="k", zorder=3,
                       label="constant velocity")
            ax.legend(fontsize=8)
        ax.set_xticks(x, [n for n, _ in sets], fontsize=8)
        ax.set_title(f"held-out {title}")
    axes[1, 0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_evaluation(result: dict, path) -> None:
    """eval.png of ``jaxrisk evaluate``: confusion matrix, accuracy against time since the
    track's start and relative to its event, and the prediction error against the horizon
    step (full-future windows) for the tubes and the constant-velocity baselines."""
    names = result["settings"]["maneuvers"]
    dt = result["settings"]["control_period_s"]
    fig, axes = plt.subplots(1, 4, figsize=(18, 4.3))
    ax = axes[0]
    conf = np.asarray(result["confusion"], np.float64)
    rows = conf / np.maximum(conf.sum(1, keepdims=True), 1)
    ax.imshow(rows, cmap="Blues", vmin=0, vmax=1)
    for a in range(len(names)):
        for b in range(len(names)):
            ax.text(b, a, f"{rows[a, b]:.2f}\n({int(conf[a, b])})", ha="center", va="center",
                    fontsize=8, color="white" if rows[a, b] > 0.6 else "black")
    ax.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(len(names)), names, fontsize=8)
    ax.set(title=f"tubes: recall per maneuver\n(balanced accuracy {result['balanced_accuracy']:.3f})",
           xlabel="predicted", ylabel="true")
    curves = result["accuracy_by_time"]
    for ax, key, xlabel in ((axes[1], "since_start", "time since track start (s)"),
                            (axes[2], "relative_to_event", "time relative to the event (s)")):
        c = curves[key]
        if c["t_s"]:
            ax.plot(c["t_s"], c["tubes"], "o-", ms=3, label="tubes")
            if "threshold" in c:
                ax.plot(c["t_s"], c["threshold"], "^--", ms=3, label="lateral-speed threshold")
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "no event annotated or detected", ha="center", va="center",
                    transform=ax.transAxes)
        if key == "relative_to_event":
            ev = curves["events"]
            ax.axvline(0.0, color="0.5", lw=0.8)
            title = f"accuracy around the event\n({ev['annotated']} annotated, {ev['detected']} detected)"
        else:
            title = "accuracy against time\n(every window)"
        ax.set(title=title, xlabel=xlabel, ylabel="accuracy", ylim=(0, 1.02))
    ax = axes[3]
    steps = result["error_by_step_m"]
    t = dt * np.arange(1, len(steps["tubes"]) + 1)
    for key, label, style in (("tubes", "tubes (mixture mean)", "o-"),
                              ("cv", "constant velocity (last two points)", "s--"),
                              ("cv_smoothed", "constant velocity (window mean)", "^:")):
        ax.plot(t, steps[key], style, ms=3, label=label)
    ax.set(title=f"prediction error, {result['windows']} full-future windows",
           xlabel="prediction horizon (s)", ylabel="distance to the true position (m)")
    ax.legend(fontsize=8)
    fig.suptitle(f"{result['data']['test_tracks']}: {result['data']['tracks']} test tracks", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
