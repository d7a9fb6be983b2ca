"""The README's study tables (``make studies``): every number from a ``hil margin`` run here.

Runs each margin search of the tables into ``runs/studies/NAME/`` (a search whose ``margin.json``
is there already is not run again: delete the folder to rerun it), a few at a time, then prints
the two tables as Markdown and writes them to ``runs/studies/tables.md``, with the commands.

    python tools/studies.py [--jobs 2] [--seeds 2] [--only quad|filter]

Quadrotor (the 20 s helix): PID, SMC, SC, SC-PSO, ideal and over the DS1104 bench
(``configs/quadrotor-pid-ds1104.toml``'s board, chains and link); criterion: the roll command's
chattering at most ten times the nominal run's (the attitude loops oscillating). Filter (1 s): HC,
SMC, SC, SC-PSO against the 5 % THD limit, the bench of ``configs/sapf-sc-ds1104.toml`` for its
ADC bits.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import tomli_w

ROOT = Path(__file__).resolve().parent.parent
OUT = Path("runs/studies")
QUAD = {"PID": "configs/quadrotor-pid.toml", "SMC": "configs/quadrotor-smc.toml",
        "SC": "configs/quadrotor-sc.toml", "SC-PSO": "configs/quadrotor-sc-pso.toml"}
QUAD_BENCH = "configs/quadrotor-pid-ds1104.toml"
QUAD_CRITERION = "commands.U2.chattering<=10*nominal"
QUAD_TRACKING_CRITERION = "metrics.x.max_abs_error<=2*nominal"
"""For jitter, loss and ADC bits, tracking: the command's chattering counts the jitter's own noise
(it fails at any jitter where the nominal command is quiet), and a held or coarsely quantised
measurement makes the command chatter less, not more."""
FILTER = {"HC": "configs/sapf-hc.toml", "SMC": "configs/sapf-smc.toml", "SC": "configs/sapf-sc.toml",
          "SC-PSO": "configs/sapf-sc-pso.toml"}
FILTER_BENCH = "configs/sapf-sc-ds1104.toml"
FILTER_CRITERION = "power.thd_pct<=5"
GE = {"loss": "gilbert-elliott", "ge_p": 0.01, "ge_r": 1.0, "ge_loss_bad": 1.0}
"""Bursts of lost measurements: a bad state entered with probability ge_p = 0.01 per frame, left
with probability ge_r (the key searched, downwards: a burst lasts 1/ge_r frames on average, 1 ms
each at 1 kHz), every frame lost in it. ge_p searched with short bursts (ge_r 0.25) found no
margin: even at ge_p = 1 (80 % lost, in bursts of 4 ms) every law held x within twice its error."""


def derived_bench(src: str, name: str, link_up: dict[str, Any] | None = None,
                  board: dict[str, Any] | None = None) -> str:
    """A copy of bench ``src`` with some link.up or board values changed, in runs/studies/ (the
    bench's sections replace a config's, so a --set of them would be undone)."""
    tree = tomllib.loads((ROOT / src).read_text())
    tree.setdefault("link", {}).setdefault("up", {}).update(link_up or {})
    tree.setdefault("board", {}).update(board or {})
    path = OUT / f"{name}.toml"
    path.write_text(f"# {src} with {link_up or board}: written by tools/studies.py\n" + tomli_w.dumps(tree))
    return str(path)


def jobs(seeds: int, only: str | None) -> dict[str, list[str]]:
    """Every search: its folder name -> the hil margin arguments."""
    out: dict[str, list[str]] = {}
    ge_bench = derived_bench(QUAD_BENCH, "quadrotor-ds1104-ge", link_up=GE)
    bits_bench = derived_bench(QUAD_BENCH, "quadrotor-ds1104-adc16", board={"adc_bits": 16})
    f_bits_bench = derived_bench(FILTER_BENCH, "sapf-ds1104-adc16", board={"adc_bits": 16})
    ge_set = [a for k, v in GE.items() for a in ("--set", f"link.up.{k}={json.dumps(v)}")]
    if only in (None, "quad"):
        for law, cfg in QUAD.items():
            for setting in ("ideal", "bench"):
                bench = ["--with-bench", QUAD_BENCH] if setting == "bench" else []
                out[f"quad-{law}-{setting}-delay"] = [cfg, "--criterion", QUAD_CRITERION, *bench, "--key",
                                                      "link.up.delay_s", "--range", "0:0.1", "--tol", "0.002",
                                                      "--linear"]
                common = [cfg, "--criterion", QUAD_TRACKING_CRITERION]
                out[f"quad-{law}-{setting}-jitter"] = [*common, *bench, "--key", "link.up.jitter_s",
                                                       "--range", "0:0.06", "--tol", "0.002", "--linear",
                                                       "--seeds", str(seeds)]
                loss = ["--with-bench", ge_bench] if setting == "bench" else ge_set
                out[f"quad-{law}-{setting}-loss"] = [*common, *loss, "--key", "link.up.ge_r",
                                                     "--range", "0.005:1", "--tol", "0.005",
                                                     "--seeds", str(seeds)]
                if setting == "bench":
                    out[f"quad-{law}-bench-bits"] = [*common, "--with-bench", bits_bench, "--key",
                                                     "board.adc_bits", "--range", "1:16"]
    if only in (None, "filter"):
        for law, cfg in FILTER.items():
            common = [cfg, "--criterion", FILTER_CRITERION]
            out[f"filter-{law}-delay"] = [*common, "--key", "link.up.delay_s", "--range", "0:0.002",
                                          "--tol", "0.00005"]
            out[f"filter-{law}-bits"] = [*common, "--with-bench", f_bits_bench, "--key", "board.adc_bits",
                                         "--range", "1:16"]
    return out


def run(name: str, args: list[str], workers: int) -> str:
    folder = OUT / name
    if (folder / "margin.json").exists():
        return f"{name}: done before"
    cmd = ["hil", "margin", *args, "--workers", str(workers), "--out", str(folder)]
    (OUT / f"{name}.cmd").write_text(shlex.join(cmd) + "\n")
    done = subprocess.run([str(Path(sys.executable).parent / "hil"), *cmd[1:]], capture_output=True,
                          text=True)
    (OUT / f"{name}.log").write_text(done.stdout + done.stderr)
    first = done.stdout.strip().splitlines()[0] if done.stdout else done.stderr
    return f"{name}: exit {done.returncode}: {first}"


def tolerated(name: str) -> tuple[str, str]:
    """(the nonlinear margin, the linear prediction) of a finished search, as table cells."""
    path = OUT / name / "margin.json"
    if not path.exists():
        return "(not run)", ""
    body = json.loads(path.read_text())
    s = body["searches"][0]
    r = s["result"]
    scale, unit = (1e3, " ms") if s["key"].endswith("_s") else (1.0, "")
    if r.get("problem"):
        return f"nominal fails ({r['problem']})", ""
    side = r.get("high") or r.get("low")
    bound = ">= " if r.get("high") else "<= "
    v = side["margin"] * scale
    text = f"{v:.4g}{unit}" if side["within_range"] else f"{bound}{v:.4g}{unit}"
    if s["key"].endswith(".ge_r"):  # as the mean burst it tolerates, in ticks (ms at 1 kHz)
        burst = f"{1 / side['margin']:.3g} ms" if side["margin"] > 0 else "any"
        text = f"{burst} (ge_r {side['margin']:.3g})" if side["within_range"] else f">= {burst}"
    if s["key"] == "board.adc_bits":
        text = f"{side['margin']}" if side["within_range"] else f"<= {side['margin']}"
    linear = r.get("linear")
    lin = ""
    if linear is not None:
        lin = "unbounded" if linear["value"] is None else f"{linear['value'] * scale:.4g}{unit}"
    return text, lin


def tables() -> str:
    lines = ["Quadrotor on the 20 s helix (criterion: for the delay `commands.U2.chattering<=10*nominal`, "
             "the attitude loops oscillating; for jitter, loss and ADC bits "
             "`metrics.x.max_abs_error<=2*nominal`; the linear prediction in brackets):", "",
             "| law | setting | delay `link.up.delay_s` | jitter `link.up.jitter_s` (uniform) "
             "| loss: longest mean burst (GE, `link.up.ge_r`) "
             "| ADC bits |", "| --- | --- | --- | --- | --- | --- |"]
    for law in QUAD:
        for setting in ("ideal", "bench"):
            cells = []
            for what in ("delay", "jitter", "loss", "bits"):
                if what == "bits" and setting == "ideal":
                    cells.append("(no ADC)")
                    continue
                v, lin = tolerated(f"quad-{law}-{setting}-{what}")
                cells.append(f"{v} ({lin})" if lin else v)
            lines.append(f"| {law} | {setting} | " + " | ".join(cells) + " |")
    lines += ["", "Shunt active filter, 1 s (criterion `power.thd_pct<=5`):", "",
              "| law | delay `link.up.delay_s` (ideal) | ADC bits (DS1104 bench) |", "| --- | --- | --- |"]
    for law in FILTER:
        delay, bits = tolerated(f"filter-{law}-delay")[0], tolerated(f"filter-{law}-bits")[0]
        lines.append(f"| {law} | {delay} | {bits} |")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--jobs", type=int, default=2, help="searches at once (default 2)")
    p.add_argument("--workers", type=int, default=1, help="runs at once in each search (default 1)")
    p.add_argument("--seeds", type=int, default=2, help="seeds of the jitter and loss searches")
    p.add_argument("--only", choices=("quad", "filter"))
    p.add_argument("--kinds", default="delay,bits,jitter,loss", help="the columns to run (default all)")
    p.add_argument("--tables", action="store_true", help="only print the tables of the searches done")
    args = p.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    if not args.tables:
        order = ("delay", "bits", "jitter", "loss")  # the cheap searches first
        todo = dict(sorted(((k, v) for k, v in jobs(args.seeds, args.only).items()
                            if k.split("-")[-1] in args.kinds.split(",")),
                           key=lambda kv: order.index(kv[0].split("-")[-1])))
        with ThreadPoolExecutor(args.jobs) as pool:
            for line in pool.map(lambda kv: run(kv[0], kv[1], args.workers), todo.items()):
                print(line, flush=True)
    text = tables()
    (OUT / "tables.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
