"""The full benchmark's results as plain-text tables and as a log-log plot."""

from __future__ import annotations

from harness import BASELINE_MAX_N, BASELINE_MAX_REPEATS

__all__ = ["format_table", "plot_throughput"]


LABELS = {
    "jaxquad": "jaxquad",
    "jax": "hand-written JAX",
    "numpy": "NumPy",
    "scipy": "solve_ivp",
    "crazyflow": "crazyflow",
    "rotorpy": "RotorPy",
}


def _fmt_rate(x: float) -> str:
    """Vehicle-steps per second, in M/s with 3 significant digits."""
    m = x / 1e6
    return f"{m:.3g}"


def _find(rows, **keys):
    for row in rows:
        if all(row.get(k) == v for k, v in keys.items()):
            return row
    return None


def format_table(res: dict) -> str:
    """The results as plain-text tables (throughput in M vehicle-steps/s)."""
    opts = res["options"]
    rows = res["results"]
    lines = [
        f"jaxquad bench: seed004 with {'+'.join(res['vehicle']['terms']) or 'no optional terms'}"
        f", {opts['steps']} steps of {opts['dt']:g} s, final state only",
        f"{res['cpu']}, {res['cores']} cores, jax {res['jax']} on {res['device']}; "
        f"load average {res['load_average_before'][0]:.2f} before, "
        f"{res['load_average_after'][0]:.2f} after",
        f"XLA_FLAGS={res.get('xla_flags') or '(none)'}; jaxquad's blocks of "
        f"{res.get('chunk') or 'N'} vehicles",
        f"M vehicle-steps/s, median of {opts['repeats']} runs (baselines: of at most "
        f"{BASELINE_MAX_REPEATS}); (x) = jaxquad's speed-up over that baseline",
        "compile s: jit(..., compiler_options=jaxquad.COMPILER_OPTIONS).lower().compile(), "
        f"median of {opts.get('compile_repeats', 3)} from empty caches (XLA's defaults in "
        "brackets); "
        "B/vehicle: XLA's memory_analysis() (arguments + outputs + temporaries) / N; "
        "fusions: kernels per step in the compiled scan body",
    ]
    impls = [
        b
        for b in ("jax", "numpy", "crazyflow", "rotorpy", "scipy")
        if any(r["impl"] == b for r in rows)
    ]
    for method in opts["methods"]:
        for dtype in opts["dtypes"]:
            head = f"{'N':>7} {'compile s':>16} {'B/vehicle':>9} {'fusions':>7} {'jaxquad':>8}"
            for b in impls:
                head += f" {LABELS[b]:>19}"
            head += f" {'max |dpos| NumPy':>17}"
            body = []
            for n in opts["n"]:
                jq = _find(rows, impl="jaxquad", method=method, dtype=dtype, n=n)
                if jq is None:
                    continue
                mem = jq.get("memory_bytes_per_vehicle")
                default = jq.get("xla_defaults", {}).get("compile_s")
                compile_cell = f"{jq['compile_s']:.2f}" + (
                    "" if default is None else f" ({default:.2f})"
                )
                line = (
                    f"{n:>7} {compile_cell:>16} "
                    f"{'-' if mem is None else f'{mem:.0f}':>9} "
                    f"{jq.get('scan_body_fusions') or '-':>7} "
                    f"{_fmt_rate(jq['vehicle_steps_per_s']):>8}"
                )
                for b in impls:
                    base = _baseline_row(rows, b, method, dtype, n)
                    if base is None:
                        cell = "-"
                    else:
                        ratio = jq["vehicle_steps_per_s"] / base["vehicle_steps_per_s"]
                        cell = f"{_fmt_rate(base['vehicle_steps_per_s'])} ({ratio:.3g}x)"
                    line += f" {cell:>19}"
                npy = _find(rows, impl="numpy", method=method, dtype=dtype, n=n)
                line += f" {'-' if npy is None else format(npy['max_pos_diff_m'], '.1e'):>17}"
                body.append(line)
            if body:
                lines += ["", f"{method} {dtype}", head, *body]
    notes = []
    if any(r["impl"] == "crazyflow" for r in rows):
        notes.append(
            "crazyflow: its fastest path, Sim._step(n_steps=T), the command held "
            "over the T steps (jaxquad reads a new command every step)"
        )
    if any(r["impl"] in ("jax", "crazyflow") for r in rows):
        notes.append(
            "jaxquad compiles with jaxquad.COMPILER_OPTIONS, the JAX baselines as written and "
            "shipped (XLA's default options)"
        )
    for impl, what in (("jax", "forward"), ("crazyflow", "forward"), ("crazyflow", "gradient")):
        same = [
            f"{r['method']} {r['dtype']} N={r['n']} "
            f"{_fmt_rate(r['jaxquad_options']['vehicle_steps_per_s'])}"
            for r in (rows if what == "forward" else res["grad"] or [])
            if r["impl"] == impl and "jaxquad_options" in r
        ]
        if same:
            notes.append(
                f"{LABELS[impl]} {what} compiled with jaxquad.COMPILER_OPTIONS, M vehicle-steps/s: "
                + ", ".join(same)
            )
    if any(r["impl"] == "rotorpy" for r in rows):
        steps = {r["steps"] for r in rows if r["impl"] == "rotorpy"}
        notes.append(
            f"RotorPy: float64 (PyTorch), timed over {min(steps)} steps, N <= "
            f"{BASELINE_MAX_N['rotorpy']}"
        )
    if any(r["impl"] == "scipy" for r in rows):
        notes.append(
            "solve_ivp: RK45, rtol 1e-3, atol 1e-6 (ode45's defaults), float64, "
            f"one vehicle at a time, N <= {BASELINE_MAX_N['scipy']}"
        )
    if res["grad"]:
        lines += [
            "",
            "gradient: value_and_grad of mean(|pos_T|^2 + |omega_T|^2) with respect to "
            "every parameter, M vehicle-steps/s; crazyflow's runs interleaved with jaxquad's",
        ]
        lines.append(
            f"{'method':>6} {'dtype':>8} {'N':>6} {'steps':>5} {'compile s':>9} "
            f"{'jaxquad':>8} {'crazyflow':>17}"
        )
        for row in res["grad"]:
            if row["impl"] != "jaxquad":
                continue
            cf = _find(
                res["grad"], impl="crazyflow", method=row["method"], dtype=row["dtype"], n=row["n"]
            )
            if cf is None:
                cell = "-"
            elif "error" in cf:
                cell = "fails"
            else:
                ratio = row["vehicle_steps_per_s"] / cf["vehicle_steps_per_s"]
                cell = f"{_fmt_rate(cf['vehicle_steps_per_s'])} ({ratio:.3g}x)"
            lines.append(
                f"{row['method']:>6} {row['dtype']:>8} {row['n']:>6} {row['steps']:>5} "
                f"{row['compile_s']:>9.2f} {_fmt_rate(row['vehicle_steps_per_s']):>8} {cell:>17}"
            )
        for cf in res["grad"]:
            if cf["impl"] == "crazyflow" and "error" in cf:
                notes.append(f"crazyflow gradient ({cf['method']}): {cf['error'][:200]}")
    if res["devices"]:
        lines += [
            "",
            "CPU devices (XLA_FLAGS=--xla_force_host_platform_device_count, "
            "batch_rollout(..., mesh=) over the vehicles), M vehicle-steps/s",
        ]
        lines.append(
            f"{'method':>6} {'dtype':>8} {'N':>7} {'1 device':>9} {'sharded':>9} "
            f"{'devices':>7} {'speed-up':>8}"
        )
        for row in res["devices"]:
            if row["devices"] == 1:
                continue
            one = _find(res["devices"], n=row["n"], devices=1)
            lines.append(
                f"{row['method']:>6} {row['dtype']:>8} {row['n']:>7} "
                f"{_fmt_rate(one['vehicle_steps_per_s']):>9} "
                f"{_fmt_rate(row['vehicle_steps_per_s']):>9} {row['devices']:>7} "
                f"{row['speedup']:>7.2f}x"
            )
    notes += res["notes"]
    if notes:
        lines += [""] + [f"note: {n}" for n in notes]
    return "\n".join(lines)


def _baseline_row(rows, impl, method, dtype, n):
    if impl == "scipy":
        return _find(rows, impl="scipy", n=n) if method == "rk4" else None
    if impl == "rotorpy":
        return _find(rows, impl="rotorpy", n=n) if method == "rk4" else None
    return _find(rows, impl=impl, method=method, dtype=dtype, n=n)


def plot_throughput(res: dict, path) -> None:
    """Log-log plot of throughput against N, one panel per (method, dtype), as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    opts = res["options"]
    combos = [(m, d) for m in opts["methods"] for d in opts["dtypes"]]
    cols = min(2, len(combos))
    rows_n = -(-len(combos) // cols)
    fig, axes = plt.subplots(
        rows_n, cols, figsize=(6.5 * cols, 4.6 * rows_n), squeeze=False, layout="constrained"
    )
    styles = {
        "jaxquad": ("C0", "o", "-"),
        "jax": ("C1", "s", "--"),
        "numpy": ("C2", "^", "-"),
        "crazyflow": ("C3", "D", "-"),
        "rotorpy": ("C4", "v", "-"),
        "scipy": ("C5", "x", "-"),
    }
    for ax, (method, dtype) in zip(axes.flat, combos, strict=False):
        for impl, (color, marker, line) in styles.items():
            pts = []
            for n in opts["n"]:
                row = _baseline_row(res["results"], impl, method, dtype, n)
                if row is not None:
                    pts.append((n, row["vehicle_steps_per_s"]))
            if pts:
                label = LABELS[impl]
                if impl in ("rotorpy", "scipy"):
                    label += " (float64)"
                xs, ys = zip(*pts, strict=True)
                ax.plot(xs, ys, marker=marker, linestyle=line, color=color, label=label)
        dev = [
            r
            for r in res["devices"]
            if r["devices"] > 1 and r["method"] == method and r["dtype"] == dtype
        ]
        if dev:
            one = [
                r
                for r in res["devices"]
                if r["devices"] == 1 and r["method"] == method and r["dtype"] == dtype
            ]
            ax.plot(
                [r["n"] for r in one],
                [r["vehicle_steps_per_s"] for r in one],
                marker="o",
                markerfacecolor="none",
                linestyle=":",
                color="C0",
                label="jaxquad, 1 device (same child process)",
            )
            ax.plot(
                [r["n"] for r in dev],
                [r["vehicle_steps_per_s"] for r in dev],
                marker="*",
                markersize=11,
                linestyle=":",
                color="C0",
                label=f"jaxquad, {dev[0]['devices']} CPU devices",
            )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("vehicles N")
        ax.set_ylabel("vehicle-steps per second")
        ax.set_title(f"{method.upper()}, {dtype}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[len(combos) :]:
        ax.set_visible(False)
    fig.suptitle(
        f"jaxquad bench: seed004 + {'+'.join(res['vehicle']['terms']) or 'rigid rotors'}, "
        f"{opts['steps']} steps of {opts['dt']:g} s; {res['cpu']}, {res['cores']} cores"
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)
