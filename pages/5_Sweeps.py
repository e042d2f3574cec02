"""Sweeps: launch a grid or random search over hyperparameters x seeds, compare its runs, fork the best.

A sweep runs in its own runner process (the CLI's ``sweep``), on the executor it names (process, thread or
Ray); this page only records the request and reads the store, refreshing while runs are active.
"""

from __future__ import annotations

from typing import Any

import streamlit as st

from dashboard import charts, state, sweeps, theme
from dashboard.widgets import PAGES, empty_state, page_header, page_setup
from ppo_core.config import ConfigError
from ppo_core.runs import RunError
from ppo_core.solved import solved_threshold
from ppo_core.store import StoreError
from ppo_core.sweep import EXECUTOR_NAMES, SweepStore, stop_sweep, sweep_table

REFRESH_SECONDS = 2
CURVE_WINDOW = 100


def _selected_sweep_id(recorded: list[dict[str, Any]]) -> int | None:
    raw = st.query_params.get(sweeps.SWEEP_PARAM)
    ids = [s["id"] for s in recorded]
    try:
        wanted = int(raw) if raw is not None else None
    except ValueError:
        wanted = None
    return wanted if wanted in ids else (ids[0] if ids else None)


def _new_sweep_form() -> None:
    home = state.home()
    with st.expander("New sweep", icon=":material/add:", expanded=not SweepStore(home).list()):
        text = st.text_area("sweep (YAML or JSON)", sweeps.EXAMPLE_SWEEP, height=230, key="sweep_text",
                            help="Keys: name, preset, config, budget (steps per run), grid {param: [values]} or "
                                 "random {param: {low, high, log} or [choices]} + trials, seeds, sample_seed.")
        cols = st.columns([2, 2, 3], vertical_alignment="bottom")
        ray_ok = sweeps.ray_installed()
        with cols[0]:
            executor = st.selectbox("executor", [e for e in EXECUTOR_NAMES if e != "ray" or ray_ok],
                                    key="sweep_exec",
                                    help=None if ray_ok else "ray: install the extra (requirements-ray.txt)")
        with cols[1]:
            max_concurrent = st.number_input("max_concurrent", 1, 256, 2, key="sweep_max_concurrent",
                                             help="Runs of this sweep training at once (this form's executor and "
                                                  "max_concurrent win over the same keys in the text).")
        with cols[2]:
            address = st.text_input("ray address", "", key="sweep_ray_address", disabled=executor != "ray",
                                    placeholder="empty: a local Ray instance; e.g. ray://head:10001 or auto")
        try:
            spec = sweeps.spec_from_text(text, executor=executor, max_concurrent=int(max_concurrent),
                                         ray_address=address.strip() or None)
        except ConfigError as exc:
            st.error(str(exc), icon=":material/error:")
            st.button("Launch sweep", disabled=True, key="sweep_launch_disabled")
            return
        st.caption(f"{len(spec.trials)} trials × {len(spec.seeds)} seeds = **{spec.num_runs} runs** of "
                   f"{theme.fmt_steps(spec.base.total_timesteps)} steps on {spec.base.env_id}, "
                   f"{spec.max_concurrent} at a time ({spec.executor} executor).")
        st.dataframe(sweeps.trials_frame(spec), hide_index=True, width="stretch",
                     height=min(250, 40 + 35 * len(spec.trials)))
        if st.button("Launch sweep", type="primary", icon=":material/rocket_launch:", key="sweep_launch"):
            try:
                with st.spinner("Starting the sweep runner…"):
                    sweep_id = sweeps.start_runner(home, spec)
            except (ConfigError, RuntimeError) as exc:
                st.error(str(exc), icon=":material/error:")
                return
            st.query_params[sweeps.SWEEP_PARAM] = str(sweep_id)
            st.rerun()


def _best_curves(rows: list[dict[str, Any]], count: int) -> None:
    best = [r for r in rows if r["best_mean_return"] is not None][:count]
    if not best:
        st.caption("No finished episodes yet.")
        return
    shown = [charts.ShownRun(state.refresh_series(r["run_id"]), f"#{r['run_id']} {r['name']}",
                             theme.run_colour(i)) for i, r in enumerate(best)]
    fig = charts.reward_figure(shown, window=CURVE_WINDOW, show_raw=False,
                               solved=solved_threshold(state.store().get_run(best[0]["run_id"])["env_id"]))
    with st.container(key="sweep_curves"):
        st.plotly_chart(fig, width="stretch", key="sweep_curves_chart")


def _fork_best(best: dict[str, Any] | None) -> None:
    """Continue the winner: a fork of its chosen checkpoint, trained on to a new total_timesteps."""
    if best is None:
        st.caption("Fork the best: waits for a run with a finished episode.")
        return
    checkpoints = {c["kind"]: c for c in state.store().checkpoints(best["run_id"]) if c["exists"]}
    if not checkpoints:
        st.caption(f"Fork the best: #{best['run_id']} has no checkpoint yet.")
        return
    cols = st.columns([3, 2, 2, 2], vertical_alignment="bottom")
    with cols[0]:
        st.markdown(f"**Best:** #{best['run_id']} {best['name']} — best mean "
                    f"{theme.fmt_return(best['best_mean_return'])}")
    with cols[1]:
        kinds = list(checkpoints)
        kind = st.selectbox("checkpoint", kinds, index=kinds.index("best") if "best" in kinds else 0,
                            key="sweep_fork_kind")
    start_step = int(checkpoints[kind]["global_step"] or 0)
    parent_total = int(state.store().get_run(best["run_id"])["total_timesteps"])
    with cols[2]:
        # By default twice the sweep's budget: a sweep ranks short runs; the winner deserves a longer one.
        total = st.number_input("total_timesteps", min_value=start_step + 1, max_value=10_000_000_000,
                                value=max(2 * parent_total, start_step + 1), step=parent_total,
                                key=f"sweep_fork_total.{best['run_id']}.{kind}",
                                help=f"The fork continues from step {start_step:,} of {kind}.pt.")
    with cols[3]:
        if st.button("Fork the best", icon=":material/call_split:", key="sweep_fork"):
            try:
                new_id = state.manager().fork(best["run_id"], kind, {"total_timesteps": int(total)})
            except (ConfigError, RunError, StoreError) as exc:
                st.error(str(exc), icon=":material/error:")
                return
            st.switch_page(PAGES["live"], query_params={"run": str(new_id)})


def _results(sweep: dict[str, Any]) -> None:
    rows = sweep_table(state.home(), sweep["id"])
    active = [r for r in rows if r["status"] in theme.ACTIVE_STATUSES]
    done = sum(r["status"] == "completed" for r in rows)
    cols = st.columns(4)
    cols[0].metric("runs", len(rows))
    cols[1].metric("active", len(active))
    cols[2].metric("completed", done)
    solved = [r["time_to_solve_s"] for r in rows if r["time_to_solve_s"] is not None]
    cols[3].metric("fastest solve", f"{min(solved):.0f} s" if solved else "—",
                   help="Training wall time until the 100-episode mean first reached the env's solved threshold.")
    if not rows:
        st.caption("This sweep's runs were deleted.")
        return
    frame = sweeps.results_frame(rows)
    with st.container(key="sweep_table"):
        st.dataframe(frame, hide_index=True, width="stretch", column_config={
            "run_id": st.column_config.NumberColumn("run", format="%d"),
            "best_mean_return": st.column_config.NumberColumn("best mean (100 ep.)", format="%.1f"),
            "time_to_solve_s": st.column_config.NumberColumn("time to solve (s)", format="%.0f",
                                                             help="until the 100-ep mean reached solved"),
        })
    left, right = st.columns(2, gap="medium")
    with left:
        st.markdown("**Hyperparameters → best mean return**")
        with st.container(key="sweep_parcoords"):
            st.plotly_chart(sweeps.parallel_coordinates(rows, sweep["params"]), width="stretch",
                            key="sweep_parcoords_chart")
    with right:
        count = st.slider("best runs to draw", 1, 10, 3, key="sweep_best_count")
        _best_curves(rows, count)
    best = next((r for r in rows if r["best_mean_return"] is not None), None)
    _fork_best(best)
    if active and st.button("Stop sweep", icon=":material/stop_circle:", key="sweep_stop"):
        stopped = stop_sweep(state.manager(), sweep["id"])
        st.toast(f"Stopping {len(stopped)} runs")


def render() -> None:
    page_setup("Sweeps")
    page_header("Sweeps", "A grid or random search over chosen hyperparameters × seeds, queued on an executor "
                "with a concurrency limit; compare the runs, then fork the best.")
    _new_sweep_form()
    recorded = SweepStore(state.home()).list()
    if not recorded:
        empty_state("No sweeps yet. Describe one above, or run `python -m ppo_core.sweep FILE` in a terminal.")
        return
    chosen_id = _selected_sweep_id(recorded)
    by_id = {s["id"]: s for s in recorded}
    picked = st.selectbox("sweep", list(by_id), index=list(by_id).index(chosen_id), key="sweep_picker",
                          format_func=lambda i: f"#{i} · {by_id[i]['name']} ({by_id[i]['executor']}, "
                                                f"{by_id[i]['runs']} runs)")
    if st.query_params.get(sweeps.SWEEP_PARAM) != str(picked):
        st.query_params[sweeps.SWEEP_PARAM] = str(picked)

    @st.fragment(run_every=REFRESH_SECONDS if by_id[picked]["active"] else None)
    def live_results() -> None:
        _results(SweepStore(state.home()).get(picked))

    live_results()


# A worker process that multiprocessing spawns while this page is Streamlit's __main__ re-runs this file as
# __mp_main__ before it starts its run; there it must not draw anything or start a run manager of its own.
if __name__ != "__mp_main__":
    render()
