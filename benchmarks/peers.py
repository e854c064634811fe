"""Peers side by side: jaxmps against PySPH (WCSPH, SISPH) and jax-sph on the same dam break, same machine, same run.

    python benchmarks/peers.py [--sizes 0.005,0.0025] [--cores 1,2]
        [--codes jaxmps,pysph-wcsph,pysph-sisph,pysph-sisph-dt1e-3,jax-sph] [--t-end 0.26] [--quick]

Geometry for every code: jaxmps's ``dam-break`` scene (column 0.15 x 0.30 m at the back wall of a
0.60 x 0.45 m tank), particle spacing dx = l0 (1,800 fluid particles at 0.005 m, 7,200 at 0.0025 m).
Each peer lives in its own virtual environment under ``benchmarks/.peers/`` (created here on first
use) and runs as a subprocess of that environment's interpreter with a small driver this script
writes next to it. The front of every code is computed from saved fluid positions with jaxmps's own
``observables.dam_break_report`` (max x of fluid from the back wall surface, plus dx/2).
Cores: ``taskset -c 0`` (1 core: OMP_NUM_THREADS=1, XLA single-threaded) or ``taskset -c 0,1``
(2 cores: OMP_NUM_THREADS=2, PySPH with --openmp, XLA default threading).

Wall time per simulated second excludes start-up and compilation: jaxmps after its first
(compiling) chunk of 10 frames; jax-sph after its own compile call (one step with dt = 0); PySPH
solve() only (setup, with the Cython build or cache hit, excluded). Timed runs must not overlap
with other benchmarks: run this under ``flock /tmp/jaxmps_timing.lock``.

Writes results/peers.json and results/peers.md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import common  # noqa: E402

PEERS = HERE / ".peers"
G = 9.81
COLUMN, TANK = (0.15, 0.30), (0.60, 0.45)
FRAME_DT = 0.0025

VENVS = {
    "pysph": dict(
        dir="pysph-venv", check="import pysph, pysph.examples.dam_break_2d, h5py",
        steps=[["install", "--upgrade", "pip", "setuptools", "wheel"],
               ["install", "pysph==1.0b2", "h5py"]]),  # builds from source, ~4-8 min on 2 cores
    "jax-sph": dict(
        dir="jaxsph-venv", check="import jax, jax_sph.solver, jax_sph.case_setup",
        # jax-sph 0.1.0 declares Requires-Python <=3.11 (excludes 3.11.x): install its pinned jax and the other
        # requirements first (so pip picks versions for this Python), then jax-sph itself without the check
        steps=[["install", "--upgrade", "pip"],
               ["install", "jax[cpu]==0.4.29", "jaxlib==0.4.29", "numpy<2", "scipy<1.15", "absl-py", "h5py",
                "jraph", "matscipy", "omegaconf", "pandas", "pyvista"],
               ["install", "--no-deps", "--ignore-requires-python", "jax-sph==0.1.0"]]),
}

# code name -> (venv, driver, extra driver args)
CODES = {
    "jaxmps": None,
    # the same scene at Courant 0.3, its chunks that would break the limit at the far wall re-run at dt/2
    "jaxmps-c0.3-halvings": None,
    "jaxmps-adaptive": None,
    "pysph-wcsph": ("pysph", "pysph_driver.py", ["--scheme", "wcsph"]),
    "pysph-sisph": ("pysph", "pysph_driver.py", ["--scheme", "sisph"]),  # dt = 0.125 h / vref (the example's rule)
    "pysph-sisph-dt1e-3": ("pysph", "pysph_driver.py", ["--scheme", "sisph", "--dt", "0.001"]),  # as shipped
    "jax-sph": ("jax-sph", "jaxsph_driver.py", []),
}
DEFAULT_CODES = "jaxmps,jaxmps-c0.3-halvings,jaxmps-adaptive,pysph-wcsph,pysph-sisph,pysph-sisph-dt1e-3,jax-sph"
JAXMPS_VARIANTS = {"jaxmps": dict(courant=None, max_dt_halvings=0),
                   "jaxmps-c0.3-halvings": dict(courant=0.3, max_dt_halvings=4),
                   "jaxmps-adaptive": dict(courant=0.3, max_dt_halvings=4, adaptive_courant=0.3)}

# MPS-Basic (C++, OpenMP) as recorded in ../shared/reference/peers.md (not re-run here)
MPS_BASIC = {
    0.005: dict(fluid=1800, total=1800 + 624 + 616, dt=2e-4, wall={1: 82.0, 2: 60.0}),
    0.0025: dict(fluid=7200, total=7200 + 1224 + 1216, dt=1e-4, wall={1: 1000.0, 2: 680.0},
                 note="~1000 s (1 thread), ~680 s (2 threads, extrapolated from 0.3 s)"),
}
MPS_BASIC_FRONT = ([0.46, 0.80, 1.14, 1.49, 1.83, 2.17, 2.52, 2.86],
                   [1.128, 1.362, 1.669, 2.008, 2.410, 2.879, 3.373, 3.829])  # its Z(T) at l0 = 0.005


# ---------------------------------------------------------------------------------------------------------------
# virtual environments and drivers


def venv_python(name: str) -> Path:
    return PEERS / VENVS[name]["dir"] / "bin" / "python"


def ensure_venv(name: str) -> Path:
    """Creates ``benchmarks/.peers/<dir>`` with its packages unless it is there and imports work."""
    spec, py = VENVS[name], venv_python(name)
    marker = PEERS / spec["dir"] / ".peers-ok"
    if marker.exists() and py.exists():
        return py
    if py.exists() and subprocess.run([str(py), "-c", spec["check"]], capture_output=True).returncode == 0:
        marker.write_text("ok\n")
        return py
    PEERS.mkdir(parents=True, exist_ok=True)
    log = PEERS / f"{name}-install.log"
    print(f"[peers] creating {PEERS / spec['dir']} (log: {log}) ...", flush=True)
    with open(log, "a") as f:
        subprocess.run([sys.executable, "-m", "venv", str(PEERS / spec["dir"])], check=True, stdout=f, stderr=f)
        for step in spec["steps"]:
            r = subprocess.run([str(py), "-m", "pip", *step], stdout=f, stderr=f)
            if r.returncode:
                raise RuntimeError(f"pip {' '.join(step)} failed in {spec['dir']} (see {log})")
    r = subprocess.run([str(py), "-c", spec["check"]], capture_output=True, text=True)
    if r.returncode:
        raise RuntimeError(f"{name} venv does not import: {r.stderr[-500:]}")
    marker.write_text("ok\n")
    return py


def write_drivers():
    PEERS.mkdir(parents=True, exist_ok=True)
    for fname, text in (("pysph_driver.py", PYSPH_DRIVER), ("jaxsph_driver.py", JAXSPH_DRIVER)):
        p = PEERS / fname
        if not p.exists() or p.read_text() != text:
            p.write_text(text)


def core_env(cores: int) -> tuple[list[str], dict]:
    env = dict(os.environ, OMP_NUM_THREADS=str(cores), PYTHONUNBUFFERED="1")
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "multi_thread_eigen" not in f and "intra_op" not in f]
    if cores == 1:
        flags += ["--xla_cpu_multi_thread_eigen=false", "intra_op_parallelism_threads=1"]
    env["XLA_FLAGS"] = " ".join(flags)
    return ["taskset", "-c", ",".join(str(c) for c in range(cores))], env


# ---------------------------------------------------------------------------------------------------------------
# runs


def run_one(code: str, l0: float, cores: int, t_end: float, timeout: float, openmp: bool = False,
            reuse: bool = False) -> dict:
    """One (code, l0, cores) run in a pinned subprocess; returns meta + front report.

    ``openmp``: PySPH with --openmp (row ``<code>+openmp``). ``reuse``: take the files of an earlier run of
    this script with the same tag when they reached ``t_end`` (no new subprocess).
    """
    name = code + ("+openmp" if openmp else "")
    tag = f"{name}_l0{l0:g}_c{cores}"
    out = PEERS / "runs" / f"{tag}.npz"
    out.parent.mkdir(parents=True, exist_ok=True)
    if reuse and out.with_suffix(".json").exists():
        meta = json.loads(out.with_suffix(".json").read_text())
        if meta.get("simulated_s", 0) >= t_end - 2 * FRAME_DT or meta.get("status", "ok") != "ok":
            print(f"[peers] {tag}: reusing the files of an earlier run", flush=True)
            return _collect(name, l0, cores, t_end, out, "reused", float("nan"))
    for p in (out, out.with_suffix(".json")):
        p.unlink(missing_ok=True)
    pin, env = core_env(cores)
    if code in JAXMPS_VARIANTS:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--_jaxmps-worker", code, "--l0", str(l0),
               "--t-end", str(t_end), "--_out", str(out.with_suffix(".json"))]
    else:
        venv, driver, extra = CODES[code]
        cmd = [str(venv_python(venv)), str(PEERS / driver), *extra, "--dx", str(l0), "--t-end", str(t_end),
               "--frame-dt", str(FRAME_DT), "--out", str(out)]
        if openmp:
            cmd.append("--openmp")
    print(f"[peers] {tag}: {' '.join(pin + cmd)}", flush=True)
    t0 = time.perf_counter()
    log = out.with_suffix(".log")
    try:
        with open(log, "w") as f:
            r = subprocess.run(pin + cmd, stdout=f, stderr=subprocess.STDOUT, env=env, timeout=timeout,
                               cwd=str(PEERS / "runs"))
        rc = r.returncode
    except subprocess.TimeoutExpired:
        rc = "timeout"
    return _collect(name, l0, cores, t_end, out, rc, time.perf_counter() - t0, timeout)


def _collect(code, l0, cores, t_end, out, rc, process_s, timeout=float("nan")) -> dict:
    log = out.with_suffix(".log")
    base = dict(code=code, l0=l0, cores=cores, t_end_requested=t_end, process_s=process_s, log=str(log))
    if rc == "reused":
        base["reused"] = True
    info_lines = [ln for ln in log.read_text(errors="replace").splitlines() if "mass=" in ln or " m=" in ln]
    if info_lines:
        base["printed_setup"] = info_lines[-1]
    if rc == "timeout":
        return dict(base, status=f"timeout after {timeout:.0f} s")
    if not out.with_suffix(".json").exists():
        tail = log.read_text(errors="replace").strip().splitlines()[-3:]
        return dict(base, status=f"crashed: exit {rc}: {' | '.join(tail)[-300:]}")
    meta = json.loads(out.with_suffix(".json").read_text())
    res = dict(meta, driver_code=meta.get("code"))
    res.update(base)
    if code in JAXMPS_VARIANTS:
        return res
    res["openmp"] = bool(meta.get("openmp", False))
    # peers: front from the saved fluid positions with jaxmps's own definition
    from jaxmps import observables as obs

    d = np.load(out)
    times, pos = d["times"], d["position"]
    if len(times) >= 2:
        res["front"] = obs.dam_break_report(times, pos, np.zeros(pos.shape[1], int), l0, COLUMN[0],
                                            tank_width=TANK[0])
    res["wall_per_simulated_second"] = meta["loop_s"] / max(meta["simulated_s"], 1e-12)
    res["particle_steps_per_s"] = meta["total"] * meta["steps"] / max(meta["loop_s"], 1e-12)
    res["dt"] = meta.get("dt", meta.get("dt_mean"))
    return res


def jaxmps_worker(code: str, l0: float, t_end: float, out: str):
    import dam_break

    r = dam_break.run(l0, t_end, **JAXMPS_VARIANTS[code])
    # a run of only compiling chunks (too short a t_end) has no cost: dam_break.run reports NaN
    status = "ok" if r["steps_timed"] else "no timed chunk: every chunk compiled (raise --t-end)"
    r.update(code=code, total=r["particles"], loop_s=r["wall_s_after_compile"],
             particle_steps_per_s=r["particles"] / (r["ms_per_step"] / 1e3),
             startup_excluded="the chunk that compiled (the first; before 85af90b also a shorter last one) excluded",
             status=status if not r["error"] else f"crashed: {r['error']}"[:200],
             xla_flags=os.environ.get("XLA_FLAGS", ""))
    Path(out).write_text(json.dumps(r, default=float))


# ---------------------------------------------------------------------------------------------------------------
# summary


def front_errors(res: dict) -> tuple:
    f = res.get("front")
    if not f:
        return (float("nan"),) * 3 + (0.0,)
    return (f["vs_koshizuka_oka_mps"]["mean_abs"], f["vs_martin_moyce"]["rms_relative"],
            f["vs_koshizuka_oka_experiment"]["rms_relative"], float(max(f["T"])) if f["T"] else 0.0)


def mps_basic_rows(sizes, cores_list):
    from jaxmps import observables as obs

    ko, mm = obs.load_reference("koshizuka_oka"), obs.load_reference("martin_moyce")
    T, Z = map(np.asarray, MPS_BASIC_FRONT)
    front = dict(T=T.tolist(), Z=Z.tolist(), vs_koshizuka_oka_mps=obs.curve_error(T, Z, *ko["mps"]),
                 vs_koshizuka_oka_experiment=obs.curve_error(T, Z, *ko["experiment"], t_range=(0.4, 3.0)),
                 vs_martin_moyce=obs.curve_error(T, Z, *mm["front"], t_range=(0.4, 3.0)))
    rows = []
    for l0 in sizes:
        rec = MPS_BASIC.get(l0)
        if rec is None:
            continue
        for c in cores_list:
            w = rec["wall"][c]
            rows.append(dict(code="MPS-Basic (C++, recorded)", l0=l0, cores=c, fluid=rec["fluid"], total=rec["total"],
                             dt=rec["dt"], steps=round(1.0 / rec["dt"]), wall_per_simulated_second=w,
                             particle_steps_per_s=rec["total"] / (w * rec["dt"]),
                             front=front if l0 == 0.005 else None,
                             status="recorded in shared/reference/peers.md, not re-run"
                                    + (f" ({rec['note']})" if "note" in rec else "")))
    return rows


def verdict(ratio: float, required: float, front_ok: bool | None = None) -> dict:
    if not math.isfinite(ratio):
        return dict(ratio=ratio, required=required, verdict="not measured")
    v = dict(ratio=ratio, required=required)
    if ratio >= required:
        v["verdict"] = "met" if front_ok in (None, True) else "speed met, front agreement worse"
    else:
        v["verdict"] = f"missed by factor {required / ratio:.2f}"
        if front_ok is False:
            v["verdict"] += "; front agreement also worse"
    if front_ok is not None:
        v["front_no_worse"] = front_ok
    return v


def summarize(results: list[dict], recorded: list[dict]) -> dict:
    def find(code, l0, c):
        for r in results:
            if r["code"] == code and r["l0"] == l0 and r["cores"] == c:
                return r
        return None

    def wall(r):
        return r.get("wall_per_simulated_second", float("nan")) if r else float("nan")

    def completed(r):
        return r is not None and r.get("status") == "ok"

    out = dict(per_run={}, targets={})
    keys = sorted({(r["l0"], r["cores"]) for r in results}, key=lambda k: (-k[0], -k[1]))
    for (l0, c), variant in ((k, v) for k in keys for v in JAXMPS_VARIANTS):
        j = find(variant, l0, c)
        if not completed(j):
            continue
        jw, jfront = wall(j), front_errors(j)[0]
        peers = [r for r in results if r["code"] not in JAXMPS_VARIANTS and r["l0"] == l0 and r["cores"] == c
                 and completed(r)]
        run_key = f"l0={l0:g},cores={c}" + ("" if variant == "jaxmps" else f",{variant}")
        entry = dict(jaxmps_wall_per_sim_s=jw)
        if peers:
            fastest = min(peers, key=wall)
            entry.update(fastest_peer=fastest["code"], fastest_peer_wall_per_sim_s=wall(fastest),
                         speedup_vs_fastest_peer=wall(fastest) / jw)
        as_good = [r for r in peers if math.isfinite(front_errors(r)[0]) and front_errors(r)[0] <= jfront]
        if as_good:
            fg = min(as_good, key=wall)
            entry.update(fastest_peer_with_front_no_worse=fg["code"],
                         speedup_vs_fastest_peer_with_front_no_worse=wall(fg) / jw)
        for r in peers:
            entry[f"speedup_vs_{r['code']}"] = wall(r) / jw
        rec = [r for r in recorded if r["l0"] == l0 and r["cores"] == c]
        if rec:
            entry["speedup_vs_mps_basic_recorded"] = rec[0]["wall_per_simulated_second"] / jw
        out["per_run"][run_key] = entry

        def no_worse(peer_front):
            if not (math.isfinite(jfront) and math.isfinite(peer_front)):
                return None
            return bool(jfront <= peer_front)

        pys = [r for r in peers if r["code"].startswith("pysph")]
        tg = {}
        if pys:
            fp = min(pys, key=wall)
            tg["vs_fastest_pysph_2x"] = dict(peer=fp["code"], **verdict(wall(fp) / jw, 2.0, no_worse(front_errors(fp)[0])),
                                             jaxmps_front=jfront, peer_front=front_errors(fp)[0])
        js = find("jax-sph", l0, c)
        if completed(js):
            pf = front_errors(js)[0]
            tg["vs_jax_sph_10x"] = dict(**verdict(wall(js) / jw, 10.0, no_worse(pf)),
                                        jaxmps_front=jfront, peer_front=pf,
                                        note="jax-sph front over T <= %.2f only%s" % (
                                            front_errors(js)[3], "" if math.isfinite(pf) else
                                            " (short run for cost: speed only, front not compared)"))
        if rec:
            tg["vs_mps_basic_3x"] = dict(**verdict(rec[0]["wall_per_simulated_second"] / jw, 3.0,
                                                   no_worse(front_errors(rec[0])[0])),
                                         note="MPS-Basic figure recorded, not re-run")
        out["targets"][run_key] = tg
    main = out["per_run"].get("l0=0.005,cores=2", {})
    out["speedup_vs_fastest_peer"] = main.get("speedup_vs_fastest_peer", float("nan"))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="0.005,0.0025")
    ap.add_argument("--cores", default="1,2")
    ap.add_argument("--codes", default=DEFAULT_CODES)
    ap.add_argument("--t-end", type=float, default=0.27,
                    help="simulated end (s); 0.27 makes jaxmps's frame count (110) a multiple of its chunk (10 "
                         "frames), so no partial last chunk is compiled inside the timed part")
    ap.add_argument("--jaxsph-t-end-large", type=float, default=0.03,
                    help="jax-sph's t_end at l0 < 0.005 (it runs ~500 s per simulated second at 0.005 already)")
    ap.add_argument("--skip", default="jax-sph@0.0025@1",
                    help="comma list of code@l0@cores runs to leave out (default: jax-sph's 1-core large run)")
    ap.add_argument("--timeout", type=float, default=900, help="per run (s)")
    ap.add_argument("--pysph-openmp-sizes", default="0.005",
                    help="l0 values at which PySPH also runs with --openmp on > 1 core (rows '+openmp'; on this "
                         "2-core VM it is ~10x slower than serial, so not at the large size by default)")
    ap.add_argument("--reuse", action="store_true",
                    help="reuse the run files of an earlier invocation where they reached t_end")
    ap.add_argument("--quick", action="store_true", help="only l0 = 0.005, 2 cores")
    ap.add_argument("--keep-other-rows", action="store_true",
                    help="keep the rows of the previous results/peers.json for the sizes and core counts this "
                         "invocation does not run again (marked with the commit and date they ran on)")
    ap.add_argument("--_jaxmps-worker", dest="worker", help=argparse.SUPPRESS)
    ap.add_argument("--l0", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--_out", dest="out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return jaxmps_worker(args.worker, args.l0, args.t_end, args.out)

    sizes = [0.005] if args.quick else [float(s) for s in args.sizes.split(",")]
    cores_list = [2] if args.quick else [int(c) for c in args.cores.split(",")]
    codes = [c.strip() for c in args.codes.split(",") if c.strip()]
    unknown = [c for c in codes if c not in CODES]
    if unknown:
        ap.error(f"unknown codes {unknown}; choose from {sorted(CODES)}")
    if max(cores_list) > (os.cpu_count() or 1):
        ap.error(f"{max(cores_list)} cores asked, {os.cpu_count()} present")
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    openmp_sizes = [float(x) for x in args.pysph_openmp_sizes.split(",") if x.strip()]

    write_drivers()
    venv_status = {}
    for v in sorted({CODES[c][0] for c in codes if CODES[c]}):
        try:
            ensure_venv(v)
            venv_status[v] = "ok"
        except Exception as e:  # record and go on with the other codes
            venv_status[v] = f"install failed: {e}"
            print(f"[peers] {v}: {venv_status[v]}", flush=True)

    results, plan_notes = [], []
    t_start = time.perf_counter()
    for l0 in sizes:
        for cores in cores_list:
            for code in codes:
                if f"{code}@{l0:g}@{cores}" in skip:
                    plan_notes.append(f"{code} at l0 = {l0:g}, {cores} core(s): skipped (--skip)")
                    continue
                if CODES[code] and venv_status.get(CODES[code][0]) != "ok":
                    results.append(dict(code=code, l0=l0, cores=cores, status=venv_status[CODES[code][0]]))
                    continue
                t_end = args.t_end
                if code == "jax-sph" and l0 < 0.005 - 1e-12:
                    t_end = min(t_end, args.jaxsph_t_end_large)
                    plan_notes.append(f"jax-sph at l0 = {l0:g}: t_end = {t_end:g} s (cost); its front is not comparable")
                variants = [False]
                if code.startswith("pysph") and cores > 1 and any(abs(l0 - x) < 1e-12 for x in openmp_sizes):
                    variants.append(True)
                for openmp in variants:
                    r = run_one(code, l0, cores, t_end, args.timeout, openmp=openmp, reuse=args.reuse)
                    results.append(r)
                    fe = front_errors(r)
                    print(f"[peers]   -> {r.get('status')}: {r.get('wall_per_simulated_second', float('nan')):.1f} "
                          f"s/sim s, front {fe[0]:.3f} L over T <= {fe[3]:.2f}, process {r.get('process_s', 0):.0f} s",
                          flush=True)
    total_s = time.perf_counter() - t_start
    reused = [f"{r['code']} l0={r['l0']:g} {r['cores']}c" for r in results if r.get("reused")]
    if reused:
        plan_notes.append("reused from an earlier invocation of this script (--reuse): " + ", ".join(reused))

    if args.keep_other_rows and (common.RESULTS / "peers.json").exists():
        old = json.loads((common.RESULTS / "peers.json").read_text())
        ran = {(r["code"], r["l0"], r["cores"]) for r in results}
        kept_from = f"commit {old['machine']['commit']}, {old['machine']['date']}"
        # a row the previous table had itself kept keeps its own origin
        kept = [dict(r, kept_from=r.get("kept_from", kept_from)) for r in old["runs"]
                if (r["code"], r["l0"], r["cores"]) not in ran]
        results = results + kept
        for origin in sorted({r["kept_from"] for r in kept}):
            from_there = [r for r in kept if r["kept_from"] == origin]
            plan_notes.append(f"{len(from_there)} rows kept from an earlier invocation ({origin}): "
                              + ", ".join(f"{r['code']} l0={r['l0']:g} {r['cores']}c" for r in from_there))
        results.sort(key=lambda r: (-r["l0"], r["cores"]))  # stable: the code order within a size and core count
        sizes = sorted(set(sizes) | {r["l0"] for r in kept}, reverse=True)
        cores_list = sorted(set(cores_list) | {r["cores"] for r in kept})
    recorded = mps_basic_rows(sizes, cores_list)
    summary = summarize(results, recorded)

    header = ["code / scheme", "l0 (m)", "cores", "particles fluid/total", "dt (s)", "steps", "wall s per sim s",
              "particle-steps/s", "mean abs dZ vs K&O MPS", "RMS rel vs Martin-Moyce", "RMS rel vs K&O exp",
              "T reached", "status"]
    rows = []
    for r in results + recorded:
        fe = front_errors(r)
        dt = r.get("dt")
        dts = "" if dt is None else (f"{dt:.3g} (adaptive, mean)" if r.get("adaptive_dt") else f"{dt:.3g}")
        rows.append([r["code"], r["l0"], r["cores"],
                     f"{r['fluid']}/{r['total']}" if "fluid" in r else "", dts, r.get("steps", ""),
                     r.get("wall_per_simulated_second", float("nan")), r.get("particle_steps_per_s", float("nan")),
                     fe[0], fe[1], fe[2], round(fe[3], 2) if r.get("front") else "", r.get("status", "")])

    def fmt_ratio(key):
        lines = []
        for k, tg in summary["targets"].items():
            if key in tg:
                lines.append(f"{k}: {tg[key].get('peer', '')} ratio {tg[key]['ratio']:.2f} -> {tg[key]['verdict']}")
        return "; ".join(lines) or "not measured"

    notes = "\n".join([
        f"Same machine, this script's runs (this invocation {total_s / 60:.1f} min; rows reused from an earlier "
        "invocation are listed under Plan), dam break column "
        f"{COLUMN[0]} x {COLUMN[1]} m in a {TANK[0]} x {TANK[1]} m tank, dx = l0 for every code, t_end = {args.t_end} s "
        "(T = t sqrt(2g/L) <= 2.9, L = 0.15 m). Front Z = x/L from the back wall surface (jaxmps's "
        "`observables.dam_break_report` on every code's saved fluid positions); mean |dZ| against Koshizuka & Oka's "
        "MPS curve over T in [0.4, 2.9], RMS relative error against the experiments over T in [0.4, 3.0] (only up to "
        "the T a run reached).",
        "Wall time per simulated second excludes start-up and compilation: jaxmps's chunk that compiles (the first, "
        "of 10 frames; before commit 85af90b also a shorter last one) is timed apart (rows kept from invocations before commit a9cd9ab "
        "counted the last chunk's compilation as stepping); jax-sph after its compile call (one step with dt = 0); PySPH "
        "its solve() only (setup with the Cython build excluded; frame output included). Particle-steps/s counts all "
        "particles (fluid + wall/dummy) each code carries.",
        "1 core: `taskset -c 0`, OMP_NUM_THREADS=1, XLA_FLAGS=--xla_cpu_multi_thread_eigen=false "
        "intra_op_parallelism_threads=1 (jaxmps, jax-sph). 2 cores: `taskset -c 0,1`, OMP_NUM_THREADS=2, XLA default threading; PySPH serial "
        "and, at l0 in --pysph-openmp-sizes, also with --openmp (rows '+openmp').",
        "PySPH 1.0b2 `examples/dam_break_2d` (schemes as the example builds them): its particle mass and smoothing "
        "length are module constants for its default dx = 0.03 (m = rho0 dx^2, h = 1.3 dx) and c0 = 10 sqrt(2 g H) "
        "uses its own H = 2 m; the driver sets them from --dx and H = 0.30 m and lays the jaxmps particles "
        "(4 wall layers); m and h as built are printed per run (`printed_setup` in the JSON). WCSPH: Wendland "
        "quintic, PEC integrator, adaptive dt from 0.125 h/c0. SISPH: quintic spline, fixed dt = 0.125 h/vref as "
        "the example computes it (`pysph-sisph`), and dt = 1e-3 s, what the shipped example actually runs because "
        "its second `configure_solver` call drops the computed dt (`pysph-sisph-dt1e-3`).",
        "jax-sph 0.1.0 (jax 0.4.29, float32), its WCSPH ('SPH') solver with the generalized wall BC, density "
        "evolution, quintic spline (h = dx, cutoff 3h), 3 wall layers, Tait EoS c0 = 10 sqrt(2gH), CFL 0.25 time "
        "step, artificial viscosity alpha scaled to 0.1 at this c0 (its code hard-codes c = 10), dynamic viscosity "
        "1e-3 Pa s; the loop is jax_sph.simulate's (one jitted step per Python iteration).",
        "jaxmps: the `dam-break` scene's fixed step (dt from Courant 0.2 at sqrt(2 g H); `jaxmps run --fixed-step`, "
        "and the step of every differentiated or vmapped rollout; `jaxmps run`'s default before 2026-12-21); "
        "jaxmps-c0.3-halvings: "
        "dt from Courant 0.3, with `max_dt_halvings=4` (a chunk that breaks the Courant limit, at the far wall, is "
        "re-run at half the step, which lengthens again once the flow allows; its dt column is the largest step); "
        "jaxmps-adaptive: the same cap and halvings with `adaptive_courant=0.3` (every step chosen from the "
        "speed so that max|u| dt / l0 = 0.3, at most the cap): what `jaxmps run dam-break` does by default "
        "since 2026-12-21.",
        "MPS-Basic rows are the figures recorded in shared/reference/peers.md (C++, BiCGSTAB, OpenMP threads), "
        "not re-run; their front errors come from its recorded Z(T) points.",
        *(f"Plan: {n}" for n in plan_notes),
        f"Targets: >= 2x less wall time than the fastest PySPH scheme: {fmt_ratio('vs_fastest_pysph_2x')}.",
        f">= 10x less than jax-sph: {fmt_ratio('vs_jax_sph_10x')}.",
        f">= 3x less than MPS-Basic (recorded): {fmt_ratio('vs_mps_basic_3x')}.",
    ])
    data = dict(speedup_vs_fastest_peer=summary["speedup_vs_fastest_peer"],
                speedup_definition="fastest re-run peer (completed, status ok) wall s per simulated second / "
                                   "jaxmps's, at l0 = 0.005 m, 2 cores; per_run has every size/cores",
                speedup_per_run=summary["per_run"], targets=summary["targets"],
                t_end=args.t_end, sizes=sizes, cores=cores_list, codes=codes, plan_notes=plan_notes,
                venvs=venv_status, total_run_s=total_s, runs=results, mps_basic_recorded=recorded)
    common.write("peers", data, header, rows, notes)


# ---------------------------------------------------------------------------------------------------------------
# driver sources (written to benchmarks/.peers/ and run with the peers' interpreters)

PYSPH_DRIVER = r'''"""PySPH driver for benchmarks/peers.py (written by it; runs in benchmarks/.peers/pysph-venv).

Runs PySPH's own example pysph.examples.dam_break_2d (schemes wcsph / sisph, unchanged equations,
kernels, integrators and time-step rules) on the jaxmps dam break geometry. The example keeps its
particle mass m = rho0 dx^2 and smoothing length h = hdx dx at module level for its default
dx = 0.03 (and c0 = 10 sqrt(2 g H) for its own H = 2 m), so --dx alone leaves m and h at the
dx = 0.03 values. This driver sets those module constants from --dx and the column height before
the application is built, and overrides create_particles with the jaxmps layout: fluid centres at
(i + 1/2) dx in [0, W] x [0, H], 4 wall layers (as the example's non-staggered tank) whose inner
surface is x = 0, y = 0 and x = tank_w, up to tank_h. It prints m and h of the particles as built.

Timing: setup() (scheme, Cython build or cache hit, particles) and solve() separately.
Writes an .npz with fluid positions per saved step and a .json with counts and timings.
"""

import argparse
import glob
import json
import os
import shutil
import sys
import time

T_START = time.perf_counter()

ap = argparse.ArgumentParser()
ap.add_argument("--scheme", choices=["wcsph", "sisph"], required=True)
ap.add_argument("--dx", type=float, required=True)
ap.add_argument("--t-end", type=float, required=True)
ap.add_argument("--frame-dt", type=float, default=0.0025)
ap.add_argument("--column", type=float, nargs=2, default=(0.15, 0.30))
ap.add_argument("--tank", type=float, nargs=2, default=(0.60, 0.45))
ap.add_argument("--openmp", action="store_true")
ap.add_argument("--dt", type=float, default=None, help="fixed time step (sisph); default: the example's own")
ap.add_argument("--out", required=True)
args = ap.parse_args()

import numpy as np  # noqa: E402

import pysph  # noqa: E402
import pysph.examples.dam_break_2d as db  # noqa: E402
from pysph.base.utils import get_particle_array  # noqa: E402

G = 9.81
W, H = args.column
TW, TH = args.tank
DX = args.dx
LAYERS = 4

# --- the fix: the example's module constants follow --dx and the column -------------------------------
db.fluid_column_width, db.fluid_column_height = W, H
db.container_width, db.container_height = TW, TH
db.dx = DX
db.h = db.hdx * DX
db.m = DX**2 * db.ro
db.vref = np.sqrt(2 * G * H)
db.co = 10.0 * db.vref
db.B = db.co * db.co * db.ro / db.gamma


class PeerDamBreak(db.DamBreak2D):
    def create_particles(self):
        dx = self.dx
        i, j = np.meshgrid(np.arange(round(W / dx)), np.arange(round(H / dx)), indexing="ij")
        xf, yf = (i.ravel() + 0.5) * dx, (j.ravel() + 0.5) * dx
        ys = -(LAYERS - 0.5) * dx + dx * np.arange(round((TH + LAYERS * dx) / dx))
        xb = (np.arange(round(TW / dx)) + 0.5) * dx
        xw, yw = [], []
        for k in range(LAYERS):
            off = (k + 0.5) * dx
            xw += [np.full(len(ys), -off), np.full(len(ys), TW + off), xb]
            yw += [ys, ys, np.full(len(xb), -off)]
        xw, yw = np.concatenate(xw), np.concatenate(yw)
        h = self.hdx * dx
        m = db.ro * dx**2
        fluid = get_particle_array(name="fluid", x=xf, y=yf, h=h, m=m, rho=db.ro)
        boundary = get_particle_array(name="boundary", x=xw, y=yw, h=h, m=m, rho=db.ro)
        self.scheme.setup_properties([fluid, boundary])
        self.kernel_corrections(fluid, boundary)
        return [fluid, boundary]


outdir = os.path.splitext(args.out)[0] + "_output"
shutil.rmtree(outdir, ignore_errors=True)  # no stale frames of an earlier run
app = PeerDamBreak(fname="peer_db")
# frames about every frame_dt: the example's first time step is 0.125 h / c0 (wcsph, adaptive) or, as its
# configure_scheme computes it, 0.125 h / vref (sisph; but its second configure_solver call drops that dt, so
# the shipped example runs sisph at the solver default 1e-3 s: peers.py passes --dt either way)
dt0 = 0.125 * db.hdx * DX / (db.co if args.scheme == "wcsph" else db.vref)
if args.scheme == "sisph" and not args.dt:
    args.dt = dt0  # pass the example's own rule explicitly, else the solver default 1e-3 s applies
dt0 = args.dt or dt0
pfreq = max(1, int(round(args.frame_dt / (dt0 * (2 if args.scheme == "wcsph" else 1)))))  # wcsph's dt about doubles
argv = ["--scheme", args.scheme, "--dx", str(DX), "--tf", str(args.t_end), "--pfreq", str(pfreq),
        "--directory", outdir, "-q"]
if args.openmp:
    argv.append("--openmp")
if args.dt:
    argv += ["--timestep", str(args.dt)]
t0 = time.perf_counter()
app.setup(argv)
setup_s = time.perf_counter() - t0
fluid = [pa for pa in app.particles if pa.name == "fluid"][0]
boundary = [pa for pa in app.particles if pa.name == "boundary"][0]
print(f"pysph {pysph.__version__} {args.scheme}: dx={DX} fluid m={fluid.m[0]:.6g} (rho0 dx^2={db.ro * DX**2:.6g}) "
      f"h={fluid.h[0]:.6g} (hdx dx={db.hdx * DX:.6g}) c0={db.co:.4g} dt0={app.solver.dt:.4g} "
      f"fluid={fluid.get_number_of_particles()} boundary={boundary.get_number_of_particles()} "
      f"openmp={args.openmp} OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}", flush=True)

status = "ok"
t0 = time.perf_counter()
try:
    app.solve()
except Exception as e:  # a blow-up surfaces as an exception in some schemes
    status = f"crashed: {type(e).__name__}: {e}"[:200]
solve_s = time.perf_counter() - t0

from pysph.solver.utils import get_files, load  # noqa: E402

times, frames, steps = [], [], []
for f in get_files(outdir, "peer_db"):
    data = load(f)
    pa = data["arrays"]["fluid"]
    times.append(float(data["solver_data"]["t"]))
    steps.append(int(data["solver_data"]["count"]))
    frames.append(np.stack([pa.get("x"), pa.get("y")], axis=1))
order = np.argsort(times)
times = np.array(times)[order]
steps = np.array(steps)[order]
frames = [frames[k] for k in order]
n_steps = int(app.solver.count)
sim_t = float(app.solver.t)
for k, r in enumerate(frames):
    if not np.isfinite(r).all() and status == "ok":
        status = f"crashed: non-finite positions at t = {times[k]:.4g} s"
        times, frames = times[:k], frames[:k]
        break
if status == "ok" and sim_t < args.t_end * (1 - 1e-6) - 1e-9:
    status = f"stopped early at t = {sim_t:.4g} s"
np.savez_compressed(args.out, times=times, position=np.stack(frames) if frames else np.zeros((0, 0, 2)))
meta = dict(code="pysph", version=pysph.__version__, scheme=args.scheme, dx=DX, h=float(fluid.h[0]),
            hdx=float(db.hdx), mass=float(fluid.m[0]), rho0=float(db.ro), c0=float(db.co),
            kernel=type(app.solver.kernel).__name__ if hasattr(app.solver, "kernel") else None,
            integrator=type(app.solver.integrator).__name__, adaptive_dt=bool(app.solver.adaptive_timestep),
            dt_initial=float(dt0), dt_mean=sim_t / max(n_steps, 1), steps=n_steps, simulated_s=sim_t,
            pfreq=pfreq, fluid=int(fluid.get_number_of_particles()),
            total=int(fluid.get_number_of_particles() + boundary.get_number_of_particles()),
            openmp=args.openmp, omp_num_threads=os.environ.get("OMP_NUM_THREADS"), setup_s=setup_s,
            startup_s=t0 - T_START, loop_s=solve_s, status=status, frames=len(frames))
with open(os.path.splitext(args.out)[0] + ".json", "w") as f:
    json.dump(meta, f, indent=1)
print(json.dumps(meta), flush=True)
'''

JAXSPH_DRIVER = r'''"""jax-sph driver for benchmarks/peers.py (written by it; runs in benchmarks/.peers/jaxsph-venv).

The jaxmps dam break (column W x H against the back wall of a tank_w x tank_h tank, spacing dx)
as a jax-sph case: n_walls layers of wall particles (jax-sph's generalized wall BC, Adami et al.
2012), Tait EoS, density evolution, artificial viscosity, CFL time step. The loop is jax-sph's own
(jax_sph.simulate): one jitted si_euler step per Python iteration with the overflow check.
Writes an .npz with the fluid positions per frame, shifted so that the tank's inner back wall is
x = 0 and the floor y = 0, and a .json with counts and timings.
"""

import argparse
import json
import math
import os
import time

T_START = time.perf_counter()

ap = argparse.ArgumentParser()
ap.add_argument("--dx", type=float, required=True)
ap.add_argument("--t-end", type=float, required=True)
ap.add_argument("--frame-dt", type=float, default=0.0025)
ap.add_argument("--column", type=float, nargs=2, default=(0.15, 0.30))
ap.add_argument("--tank", type=float, nargs=2, default=(0.60, 0.45))
ap.add_argument("--n-walls", type=int, default=3)
ap.add_argument("--float64", action="store_true")
ap.add_argument("--out", required=True)
args = ap.parse_args()

import jax  # noqa: E402

if args.float64:
    jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

import jax_sph  # noqa: E402
from jax_sph import partition  # noqa: E402
from jax_sph.case_setup import SimulationSetup  # noqa: E402
from jax_sph.defaults import set_defaults  # noqa: E402
from jax_sph.integrator import si_euler  # noqa: E402
from jax_sph.jax_md.partition import Sparse  # noqa: E402
from jax_sph.solver import WCSPH  # noqa: E402
from jax_sph.utils import Tag, pos_init_cartesian_2d  # noqa: E402

G = 9.81


class PeerDamBreak(SimulationSetup):
    """Column (W, H) at the left wall of a (tank_w, tank_h) tank; walls left, bottom, right (open top)."""

    def __init__(self, cfg):
        super().__init__(cfg)
        sp = cfg.case.special
        self.W, self.H, self.tank_w, self.tank_h = sp.W, sp.H, sp.tank_w, sp.tank_h
        self.offset_vec = np.full(2, cfg.solver.n_walls * cfg.case.dx)

    def _walls(self, dx, n):
        t = n * dx
        vertical = np.asarray(pos_init_cartesian_2d(np.array([t, self.tank_h + t]), dx))
        bottom = np.asarray(pos_init_cartesian_2d(np.array([self.tank_w, t]), dx)) + np.array([t, 0.0])
        return np.concatenate([vertical, bottom, vertical + np.array([self.tank_w + t, 0.0])])

    def _box_size2D(self, n_walls):
        # periodic box: a margin of > 3 h beyond the walls and above the tank keeps images apart
        t, m = n_walls * self.case.dx, 0.1
        return np.array([self.tank_w + 2 * t + m, self.tank_h + t + m])

    def _init_pos2D(self, box_size, dx, n_walls):
        t = n_walls * dx
        fluid = np.asarray(pos_init_cartesian_2d(np.array([self.W, self.H]), dx)) + t
        walls = self._walls(dx, n_walls)
        r = np.concatenate([walls, fluid])
        tag = np.concatenate([np.full(len(walls), Tag.SOLID_WALL), np.full(len(fluid), Tag.FLUID)])
        return jnp.asarray(r), jnp.asarray(tag, dtype=int)

    def _init_walls_2d(self, dx, n_walls):
        return self._walls(dx, n_walls)

    def _box_size3D(self, n_walls):
        raise NotImplementedError

    def _init_walls_3d(self, dx, n_walls):
        raise NotImplementedError

    def _init_velocity2D(self, r):
        return jnp.zeros_like(r)

    def _init_velocity3D(self, r):
        return jnp.zeros_like(r)

    def _external_acceleration_fn(self, r):
        return jnp.zeros_like(r).at[:, 1].set(-self.case.g_ext_magnitude)

    def _boundary_conditions_fn(self, state):
        wall = (state["tag"] == Tag.SOLID_WALL)[:, None]
        for k in ("u", "v", "dudt", "dvdt"):
            state[k] = jnp.where(wall, 0.0, state[k])
        state["p"] = jnp.where(wall[:, 0], 0.0, state["p"])
        return state


cfg = set_defaults()
cfg.config = os.path.join(os.path.dirname(os.path.abspath(args.out)), "peer_db.yaml")  # only names the case
cfg.dtype = "float64" if args.float64 else "float32"
cfg.case.dim = 2
cfg.case.dx = args.dx
cfg.case.g_ext_magnitude = G
cfg.case.rho_ref = 1000.0
cfg.case.viscosity = 1.0e-3  # dynamic viscosity of water (Pa s)
cfg.case.u_ref = math.sqrt(2 * G * args.column[1])  # as jax-sph's db case: sqrt(2 g H)
cfg.case.c_ref_factor = 10.0
cfg.case.special = OmegaConf.create(dict(W=args.column[0], H=args.column[1], tank_w=args.tank[0], tank_h=args.tank[1]))
cfg.solver.name = "SPH"
cfg.solver.is_bc_trick = True
cfg.solver.density_evolution = True
# jax-sph's artificial viscosity hard-codes c_ab = 10 (u_ref = 1 of its nondimensional cases); scale alpha so
# that alpha_eff = 0.1 at this case's c_ref = 10 u_ref (as in its db.yaml)
c_ref = cfg.case.c_ref_factor * cfg.case.u_ref
cfg.solver.artificial_alpha = 0.1 * c_ref / 10.0
cfg.solver.n_walls = args.n_walls
cfg.solver.t_end = args.t_end
cfg.solver.dt = None  # CFL
cfg.kernel.name = "QSK"
cfg.io.write_type = []

case = PeerDamBreak(cfg)
(cfg, box_size, state, g_ext_fn, bc_fn, nw_fn, eos_fn, key, displacement_fn, shift_fn) = case.initialize()
dt = float(cfg.solver.dt)
solver = WCSPH(displacement_fn, eos_fn, g_ext_fn, cfg.case.dx, cfg.case.dim, dt, cfg.case.c_ref,
               cfg.solver.eta_limiter, cfg.solver.name, cfg.kernel.name, cfg.solver.is_bc_trick,
               cfg.solver.density_evolution, cfg.solver.artificial_alpha, cfg.solver.free_slip,
               cfg.solver.density_renormalize, cfg.solver.heat_conduction)
forward = solver.forward_wrapper()
neighbor_fn = partition.neighbor_list(displacement_fn, box_size, r_cutoff=solver._kernel_fn.cutoff,
                                      backend=cfg.nl.backend, capacity_multiplier=1.25, mask_self=False,
                                      format=Sparse, num_particles_max=state["r"].shape[0],
                                      num_partitions=cfg.nl.num_partitions, pbc=np.array(cfg.case.pbc))
num_particles = (state["tag"] != Tag.PAD_VALUE).sum()
neighbors = neighbor_fn.allocate(state["r"], num_particles=num_particles)
advance = jax.jit(si_euler(cfg.solver.tvf, forward, shift_fn, bc_fn, nw_fn))

tag = np.asarray(state["tag"])
fluid = tag == Tag.FLUID
mass = np.asarray(state["mass"])
print(f"jax-sph {getattr(jax_sph, '__version__', '0.1.0')}: dx={args.dx} h={solver._kernel_fn.cutoff / 3:.6g} "
      f"cutoff={solver._kernel_fn.cutoff:.6g} mass={mass[fluid][0]:.6g} (rho0 dx^2={1000.0 * args.dx**2:.6g}) "
      f"dt={dt:.4g} c0={c_ref:.4g} fluid={int(fluid.sum())} total={len(tag)} dtype={state['r'].dtype}", flush=True)

# compile (as jax_sph.simulate does: one advance with dt = 0)
t0 = time.perf_counter()
_s, _n = advance(0.0, state, neighbors)
_s["v"].block_until_ready()
compile_s = time.perf_counter() - t0
startup_s = time.perf_counter() - T_START

n_steps = int(round(args.t_end / dt))
every = max(1, int(round(args.frame_dt / dt)))
offset = args.n_walls * args.dx
times, frames = [0.0], [np.asarray(state["r"])[fluid] - offset]
reallocations, status = 0, "ok"
t0 = time.perf_counter()
for step in range(1, n_steps + 1):
    state_, neighbors_ = advance(dt, state, neighbors)
    if neighbors_.did_buffer_overflow:
        reallocations += 1
        neighbors = neighbor_fn.allocate(state["r"], num_particles=num_particles)
        state, neighbors = advance(dt, state, neighbors)
    else:
        state, neighbors = state_, neighbors_
    if step % every == 0 or step == n_steps:
        r = np.asarray(state["r"])[fluid] - offset
        if not np.isfinite(r).all():
            status = f"crashed: non-finite positions at t = {step * dt:.4g} s"
            break
        times.append(step * dt)
        frames.append(r)
loop_s = time.perf_counter() - t0

np.savez_compressed(args.out, times=np.array(times), position=np.stack(frames))
meta = dict(code="jax-sph", version="0.1.0", jax=jax.__version__, dx=args.dx, h=float(solver._kernel_fn.cutoff / 3),
            kernel="quintic spline (QSK), cutoff 3h", mass=float(mass[fluid][0]), rho0=1000.0,
            c0=float(c_ref), dt=dt, steps=step, simulated_s=times[-1], fluid=int(fluid.sum()), total=int(len(tag)),
            n_walls=args.n_walls, artificial_alpha=float(cfg.solver.artificial_alpha), dtype=str(state["r"].dtype),
            compile_s=compile_s, startup_s=startup_s, loop_s=loop_s, neighbor_reallocations=reallocations,
            process_s=time.perf_counter() - T_START, status=status)
with open(os.path.splitext(args.out)[0] + ".json", "w") as f:
    json.dump(meta, f, indent=1)
print(json.dumps(meta), flush=True)
'''


if __name__ == "__main__":
    main()
