"""Timing helpers shared by the benchmarks: warm up, then the median of repeated timed runs."""
import json
import statistics
import time

import jax

from freqfm_jax import provenance

# Dense bf16 tensor-core peaks by the vendors' datasheets (TFLOP/s), for MFU.
BF16_PEAK_TFLOPS = {"H100": 989.0, "H200": 989.0}


def device_name() -> str:
    d = jax.devices()[0]
    return getattr(d, "device_kind", d.platform)


def bf16_peak() -> float:
    kind = device_name()
    for name, peak in BF16_PEAK_TFLOPS.items():
        if name in kind:
            return peak * 1e12
    return float("nan")


def write_json(path, record: dict):
    """A benchmark's figures as JSON, with the provenance record under "provenance"."""
    with open(path, "w") as f:
        json.dump({**record, "provenance": provenance.record()}, f, indent=1)


def time_fn(fn, *args, warmup=3, repeats=20):
    """Median wall time (s) of fn(*args), synchronising on its outputs."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def print_table(title, header, rows):
    """A markdown table under its title and the line of versions and device it was measured on
    (figures compare only within one such line)."""
    print(f"\n{title}")
    print(f"({provenance.describe()})")
    print("| " + " | ".join(header) + " |")
    print("|" + "|".join("---" for _ in header) + "|")
    for row in rows:
        print("| " + " | ".join(str(c) for c in row) + " |")


def trace_events(trace_dir, device: bool):
    """Complete ("X") events of the newest perfetto trace under trace_dir (a jax.profiler.trace
    directory): those of GPU processes (device=True) or of host processes (device=False)."""
    import glob
    import gzip
    import os

    files = glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True)
    if not files:
        raise FileNotFoundError(f"no perfetto trace under {trace_dir}")
    with gzip.open(max(files, key=os.path.getmtime)) as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {e["pid"]: e["args"]["name"] for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    wanted = {pid for pid, name in names.items()
              if ("/device:GPU" in name if device else "/device:" not in name)}
    return [e for e in events if e.get("ph") == "X" and e.get("pid") in wanted]


def trace_kernels(trace_dir):
    """GPU kernel events of the newest perfetto trace under trace_dir -> [(name, hlo_op, us)]."""
    return [(e["name"], (e.get("args") or {}).get("hlo_op", ""), e.get("dur", 0.0))
            for e in trace_events(trace_dir, device=True)]


def hlo_key(name):
    """An HLO instruction name as GPU kernels and trace events spell it (dots, dashes -> _)."""
    return name.replace(".", "_").replace("-", "_")


def hlo_scopes(hlo_text, scopes):
    """Optimised HLO text -> {instruction name (dots as underscores): the innermost of `scopes`
    (jax.named_scope names) in its op_name, or "(other)"}. An instruction without an op_name
    (GPU fusions often carry none) takes the most common scope of the computation it calls."""
    import collections
    import re

    def innermost(op_name):
        inner = [p for p in op_name.split("/") if p in scopes]
        return inner[-1] if inner else "(other)"

    instr = re.compile(r'^\s*(?:ROOT )?%?([\w.\-]+) = ')
    header = re.compile(r'^\s*(?:ENTRY )?%?([\w.\-]+) .*\{\s*$')
    by_comp = collections.defaultdict(collections.Counter)  # computation -> scope counts
    named, calls, comp = {}, {}, None
    for line in hlo_text.splitlines():
        m = instr.match(line)
        if not m:
            h = header.match(line)
            comp = h.group(1) if h else comp
            continue
        op = re.search(r'op_name="([^"]+)"', line)
        if op:
            scope = named[hlo_key(m.group(1))] = innermost(op.group(1))
            by_comp[comp][scope] += 1
        else:
            called = re.search(r'calls=%?([\w.\-]+)', line)
            if called:
                calls[hlo_key(m.group(1))] = called.group(1)
    for name, called in calls.items():
        counts = by_comp.get(called)
        if counts:
            named[name] = counts.most_common(1)[0][0]
    return named


def kernel_table(trace_dir, top, hlo_text=None, scopes=()):
    """Print the top GPU kernels by total time; with hlo_text also the time per named scope of
    the fused instruction (e.g. MJX's collision, solve)."""
    import collections

    try:
        kernels = trace_kernels(trace_dir)
    except FileNotFoundError as e:
        print(e)
        return
    totals, counts = collections.Counter(), collections.Counter()
    for name, _, us in kernels:
        totals[name] += us
        counts[name] += 1
    total = sum(totals.values())
    if not total:
        print(f"no GPU kernel events in the trace under {trace_dir} (a CPU run?)")
        return
    rows = [[name[:70], counts[name], f"{us / 1e3:.2f}", f"{100 * us / total:.1f}%"]
            for name, us in totals.most_common(top)]
    print_table(f"GPU kernels over the traced calls (total {total / 1e3:.1f} ms)",
                ["kernel", "calls", "ms", "share"], rows)
    if hlo_text:
        names = hlo_scopes(hlo_text, set(scopes))
        by_scope, unmapped = collections.Counter(), collections.Counter()
        for name, hlo_op, us in kernels:
            keys = [hlo_key(k) for k in (hlo_op, name) if k]
            scope = next((names[k] for k in keys if k in names), None)
            if scope is None:
                scope = "(unmapped: library call or unnamed kernel)"
                unmapped[f"{name[:50]} [{hlo_op}]"] += us
            by_scope[scope] += us
        print_table("GPU time by innermost named scope of the fused instruction",
                    ["scope", "ms", "share"],
                    [[f, f"{us / 1e3:.2f}", f"{100 * us / total:.1f}%"]
                     for f, us in by_scope.most_common()])
        if unmapped:  # says why a kernel found no instruction (names, library calls)
            print_table("largest unmapped kernels [their hlo_op]", ["kernel", "ms"],
                        [[k, f"{us / 1e3:.2f}"] for k, us in unmapped.most_common(8)])


def parse_option(text, flag="--option"):
    """NAME=VALUE -> (name, bool / int / float / str value): XLA compiler_options (--option),
    MjOption fields (--opt)."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise SystemExit(f"{flag} expects NAME=VALUE, got {text!r}")
    if value.lower() in ("true", "false"):
        return name, value.lower() == "true"
    for kind in (int, float):
        try:
            return name, kind(value)
        except ValueError:
            pass
    return name, value


def parse_env_args(parser):
    """Adds the env benchmarks' shared flags to `parser` and parses the command line: --scenes
    (default: every registry scene) and --opt NAME=VALUE (repeatable), a MuJoCo solver option (a
    field of mujoco.MjOption) that replaces physics.py's for the run
    (sim.env.Env(physics_options=...)). Returns (args, {name: value} of the --opt settings)."""
    from freqfm_jax.sim import scenes  # here: the model benchmarks need no MuJoCo

    parser.add_argument("--scenes", nargs="+", default=list(scenes.SCENES))
    parser.add_argument("--opt", action="append", default=[], metavar="NAME=VALUE",
                        help="a MuJoCo solver option replacing physics.py's, e.g. ls_iterations=2")
    args = parser.parse_args()
    return args, dict(parse_option(o, "--opt") for o in args.opt)


def options_label(options) -> str:
    """', name=value' per option, for a table title ('' when none)."""
    return "".join(f", {k}={v}" for k, v in options.items())
