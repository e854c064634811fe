"""Command line: ``jaxmps run | plot | scenes | sweep | calibrate``.

Examples::

    jaxmps run dam-break --out runs/dam-break
    jaxmps run dam-break --l0 0.01 --t-end 0.5 --set material=solid --set mu=0.4
    jaxmps run hydrostatic --t-end 5 --set width=0.3
    jaxmps plot runs/dam-break
    jaxmps scenes
    jaxmps calibrate repose --target repose_angle_deg=20 --fit mu --l0 0.01 --jacobian secant --out runs/cal
"""

from __future__ import annotations

import argparse
import os
import sys

HOST_DEVICE_FLAG = "--xla_force_host_platform_device_count"
HOST_DEVICES_HELP = ("on a CPU, start JAX with N host devices so N members run at once, one per core (default: the "
                     f"usable cores; 1: one device; ignored where XLA_FLAGS already sets {HOST_DEVICE_FLAG} or the "
                     "members run on GPUs)")


def parse_value(text: str, default):
    """Parses a ``--set`` value to the type of the option's default (bool, int, float or str)."""
    low = text.strip().lower()
    if isinstance(default, bool):
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"expected true or false, got {text!r}")
    if isinstance(default, int) and not isinstance(default, bool):
        try:
            return int(text)
        except ValueError:
            raise ValueError(f"expected an integer, got {text!r}") from None
    if isinstance(default, float) or default is None:
        try:
            return float(text)
        except ValueError:
            if default is None:
                return text
            raise ValueError(f"expected a number, got {text!r}") from None
    return text


def parse_sets(scene_name: str, items) -> dict:
    """``["name=value", ...]`` → options dict, typed by each option's default; unknown names are errors."""
    from .scenes import _suggest, scene_options

    known = scene_options(scene_name)
    options = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: write it as name=value, e.g. --set mu=0.4")
        key, value = item.split("=", 1)
        key = key.strip().replace("-", "_")
        if key not in known:
            raise ValueError(f"--set {key}: unknown option for scene {scene_name!r}.{_suggest(key, list(known))} "
                             f"Run 'jaxmps scenes' to list every option.")
        try:
            options[key] = parse_value(value, known[key])
        except ValueError as e:
            raise ValueError(f"--set {key}={value}: {e}") from None
    return options


def _scene_help() -> str:
    from .scenes import SCENES

    lines = []
    for name, fn in SCENES.items():
        doc = (fn.__doc__ or "").strip().splitlines()[0]
        lines.append(f"  {name:18s} {doc}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxmps", description="Differentiable MPS solver for fluids and granular solids.",
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser(
        "run", help="run a scene and write its outputs",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run a scene and write trajectory.h5 (+ trajectory.xdmf for ParaView), summary.json and PNG "
                    "snapshots into --out.\n\nScenes:\n" + _scene_help() +
                    "\n\nEvery scene option, parameter (rho, nu, mu, c_w, c_x) and solver setting (pressure_source, "
                    "cg_tol, ...) can be set with --set name=value; 'jaxmps scenes' lists them with defaults.")
    run.add_argument("scene", help="scene name (see above)")
    run.add_argument("--l0", type=float, default=None, help="particle spacing in m (scene default: 0.005 for dam-break)")
    run.add_argument("--t-end", type=float, default=None, help="simulated end time in s (scene default)")
    run.add_argument("--dt", type=float, default=None, help="a fixed time step in s (the scene's default: Courant 0.2 "
                     "at sqrt(2 g H)); with --adaptive-courant, the cap of the adaptive step")
    run.add_argument("--frame-dt", type=float, default=None, help="time between saved frames in s (default t_end/50)")
    run.add_argument("--out", default=None, help="output folder (default runs/SCENE)")
    run.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="set a scene option, "
                     "parameter or solver setting; repeatable. Solids get granular_model=coulomb (pairwise Coulomb "
                     "contacts with a hard core) unless granular_model=paper (the paper's friction) is set")
    run.add_argument("--float64", action="store_true", help="run in double precision")
    run.add_argument("--resume", action="store_true", help="continue the killed or stopped run in --out from its "
                     "checkpoint (same scene and options; a larger --t-end extends it)")
    run.add_argument("--max-dt-halvings", type=int, default=None, metavar="N",
                     help="re-run a chunk that breaks the Courant limit (or goes non-finite) at half the time step, "
                     "down to dt/2^N, and lengthen it again once the flow allows (default 0 for a fixed step, "
                     "4 for the fluid dam break's default adaptive step)")
    run.add_argument("--adaptive-courant", type=float, default=None, metavar="C",
                     help="choose every time step from the speed so that max|u| dt / l0 = C (e.g. 0.3), never above the "
                     "scene's dt (give a larger --dt as the cap) nor below dt/16 (dt/2^N with a larger --max-dt-halvings, "
                     "which also re-runs a chunk that breaks the limit). Default: the fluid dam break steps at "
                     "C = 0.3 under a cap at Courant 0.3 of sqrt(2 g H) unless --dt or --fixed-step is given; every "
                     "other scene at its fixed dt")
    run.add_argument("--fixed-step", action="store_true",
                     help="step at the scene's fixed dt (Courant 0.2 at sqrt(2 g H)) also where the default is adaptive")
    run.add_argument("--settle-speed", type=float, default=None, metavar="M_PER_S",
                     help="stop once every moving particle has been slower than this for 0.1 s (checked after "
                          "each chunk of frames) instead of running to --t-end, e.g. 1e-3 for a granular pile")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument("--no-pictures", action="store_true", help="skip the PNG snapshots")

    plot = sub.add_parser("plot", help="draw snapshots and an animation of a finished run")
    plot.add_argument("out", help="a run's output folder (holding trajectory.h5)")
    plot.add_argument("--color-by", default="pressure", choices=["pressure", "speed", "kind"])
    plot.add_argument("--no-animation", action="store_true")

    sw = sub.add_parser("sweep", help="run a grid of parameter sets as one vmapped (and sharded) batch",
                        description="Run every combination of the --grid values as one vmapped rollout, sharded "
                                    "over all devices; writes sweep.csv (a row per member), sweep.h5 and sweep.png "
                                    "into --out, and resumes from what sweep.csv already holds.")
    sw.add_argument("scene")
    sw.add_argument("--grid", action="append", default=[], metavar="NAME=START:STOP:COUNT|V1,V2,...",
                    help="a traced parameter to vary (rho, nu, mu, c_w, c_x); repeatable; every combination "
                         "is one member")
    sw.add_argument("--samples", default=None, metavar="FILE.csv",
                    help="instead of --grid: a CSV with a header of parameter names and one member per row "
                         "(e.g. parameter sets drawn at random)")
    sw.add_argument("--observable", action="append", default=None, metavar="NAME",
                    help="an observable to report (runout_m, final_height_m, repose_angle_deg, ...); repeatable; "
                         "default all")
    sw.add_argument("--t-end", type=float, required=True, help="simulated time of every member (s)")
    sw.add_argument("--out", default=None, help="output folder (default runs/SCENE-sweep)")
    sw.add_argument("--l0", type=float, default=None)
    sw.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    sw.add_argument("--batch-size", type=int, default=None, help="members per compiled batch (default: all)")
    sw.add_argument("--vmap-width", default="auto", metavar="auto|all|N",
                    help="members stepped in lockstep under vmap (default auto: one per device on CPUs, where a "
                         "wide vmap is slower than a loop; the whole batch on GPUs)")
    sw.add_argument("--host-devices", type=int, default=None, metavar="N", help=HOST_DEVICES_HELP)
    sw.add_argument("--settle-speed", type=float, default=None, metavar="M_PER_S",
                    help="stop each member once every moving particle is slower than this (checked every "
                         "0.05 s, three checks in a row) instead of running it to --t-end; adds settled_at_s")

    cal = sub.add_parser(
        "calibrate", help="fit traced parameters (mu, c_w, ...) to measured observables by gradient descent",
        description="Fit --fit parameters so the ensemble-mean observables of SCENE match the --target values, "
                    "differentiating the whole rollout (forward mode, Gauss-Newton). Each fitted parameter starts "
                    "from its --set value or its default. Writes calibration.json (fitted values under 'fitted', "
                    "loss and parameter history, iterations, simulator evaluations, wall time, identifiability) "
                    "and calibration.png into --out.")
    cal.add_argument("scene")
    cal.add_argument("--target", action="append", required=True, metavar="OBSERVABLE=VALUE",
                     help="a measurement, e.g. repose_angle_deg=30 or runout_m=0.25; repeatable")
    cal.add_argument("--fit", action="append", required=True, metavar="NAME",
                     help="a parameter to fit (mu, c_w, c_x, nu, rho); repeatable")
    cal.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    cal.add_argument("--l0", type=float, default=None)
    cal.add_argument("--t-end", type=float, default=None, help="simulated time of each rollout (s)")
    cal.add_argument("--members", type=int, default=4, help="ensemble size (perturbed initial conditions)")
    cal.add_argument("--max-iter", type=int, default=20)
    cal.add_argument("--tol", type=float, default=0.05, help="stop when every |o - t| / scale is below this "
                     "(scale: 1 degree, 1 cm)")
    cal.add_argument("--method", default="gauss-newton", choices=["gauss-newton", "adam"])
    cal.add_argument("--jacobian", default="rollout", choices=["rollout", "secant"],
                     help="Gauss-Newton Jacobian: the rollout derivative (default) or derivative-free secant updates")
    cal.add_argument("--verify", action="store_true", help="re-simulate the fit with fresh perturbations")
    cal.add_argument("--float64", action="store_true")
    cal.add_argument("--out", default=None, help="output folder (default runs/SCENE-calibration)")
    cal.add_argument("--host-devices", type=int, default=None, metavar="N", help=HOST_DEVICES_HELP)

    sub.add_parser("scenes", help="list the scenes and every option with its default")
    return parser


def run_stepping(scene, args):
    """How ``jaxmps run`` steps ``scene`` → ``(scene, adaptive_courant, max_dt_halvings)``.

    The fluid dam break (:func:`jaxmps.scenes.prefers_adaptive_step`) steps adaptively under the
    Courant-0.3 cap unless ``--dt``, ``--adaptive-courant`` or ``--fixed-step`` says otherwise; every
    other scene at its fixed ``dt``. ``--max-dt-halvings`` applies to either.
    """
    from .scenes import adaptive_stepping, prefers_adaptive_step

    adaptive, halvings = args.adaptive_courant, args.max_dt_halvings
    if adaptive is None and args.dt is None and not args.fixed_step and prefers_adaptive_step(scene):
        scene, stepping = adaptive_stepping(scene)
        adaptive = stepping["adaptive_courant"]
        halvings = stepping["max_dt_halvings"] if halvings is None else halvings
    return scene, adaptive, 0 if halvings is None else halvings


def _cmd_run(args) -> int:
    import jax

    if args.float64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from .record import run_and_record
    from .rollout import SimulationError
    from .scenes import build_scene

    options = parse_sets(args.scene, args.set)
    for name in ("l0", "dt"):
        value = getattr(args, name)
        if value is not None:
            options[name] = value
    scene = build_scene(args.scene, dtype=jnp.float64 if args.float64 else jnp.float32, **options)
    if args.fixed_step and args.adaptive_courant is not None:
        print("jaxmps: error: --fixed-step and --adaptive-courant exclude each other; give one", file=sys.stderr)
        return 2
    scene, adaptive, halvings = run_stepping(scene, args)
    out = args.out or f"runs/{args.scene}"
    step_text = (f"adaptive step at Courant {adaptive:g}, at most {float(scene.params.dt):.3g} s" if adaptive
                 else f"dt = {float(scene.params.dt):.3g} s")
    model_text = f", granular model {scene.info.get('granular_model')}" if scene.spec.has_solid else ""
    print(f"jaxmps: {scene.name}, {scene.state.n_particles} particles, {step_text}{model_text} -> {out}")
    try:
        summary = run_and_record(scene, out, args.t_end, args.frame_dt, progress=not args.no_progress,
                                 pictures=not args.no_pictures, resume=args.resume,
                                 max_dt_halvings=halvings, adaptive_courant=adaptive, settle_speed=args.settle_speed)
    except FileNotFoundError as e:
        print(f"jaxmps: error: {e}", file=sys.stderr)
        return 2
    except SimulationError as e:
        print(f"jaxmps: error: {e}", file=sys.stderr)
        print(f"jaxmps: frames so far are in {out}/trajectory.h5; summary in {out}/summary.json", file=sys.stderr)
        return 1
    wps = summary.get("wall_per_simulated_second")
    print(f"jaxmps: {summary['steps']} steps in {summary['wall_time_s']:.1f} s (+{summary['compile_time_s']:.1f} s "
          f"first chunk incl. compile)" + (f", {wps:.1f} s per simulated second" if wps else ""))
    if summary.get("stopped_settled"):
        print(f"jaxmps: settled (every particle slower than {args.settle_speed:g} m/s for 0.1 s); stopped at "
              f"t = {summary['t_reached']:.3f} s")
    observables = summary.get("observables", {})
    front = observables.get("surge_front")
    if front:
        error = front["vs_koshizuka_oka_mps"]
        if error["n_points"]:
            print(f"jaxmps: surge front vs Koshizuka & Oka MPS: mean |dZ| = {error['mean_abs']:.3f} L "
                  f"over {error['n_points']} of its points")
        else:  # the comparison window starts at T = 0.4
            print("jaxmps: surge front vs Koshizuka & Oka MPS: no figure, the run ends before T = t sqrt(2g/L) "
                  "reaches 0.4 (run longer, e.g. the scene's default --t-end)")
    if "runout_m" in observables:
        angle = observables["repose_angle_deg"]
        settle = observables["settle_time_s"]
        print(f"jaxmps: angle of repose {'-' if angle is None else f'{angle:.2f} deg'}, run-out "
              f"{observables['runout_m']:.3f} m, height at the back wall {observables['final_height_m']:.3f} m, "
              + ("not settled" if settle is None else f"settled at {settle:.2f} s"))
    print(f"jaxmps: wrote {out}/trajectory.h5, trajectory.xdmf, summary.json and pictures")
    return 0


def usable_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def host_device_environment(n: int) -> dict | None:
    """The environment under which JAX has ``n`` CPU devices, or None where there is nothing to change:
    ``n`` is 1, ``XLA_FLAGS`` already sets the count, the default backend is not the CPU, or JAX
    has ``n`` devices already."""
    flags = os.environ.get("XLA_FLAGS", "")
    if n <= 1 or HOST_DEVICE_FLAG in flags:
        return None
    import jax

    if jax.default_backend() != "cpu" or len(jax.devices()) >= n:
        return None
    return {**os.environ, "XLA_FLAGS": f"{flags} {HOST_DEVICE_FLAG}={n}".strip()}


def _use_host_devices(args) -> None:
    """Re-starts this command with ``--host-devices`` CPU devices where JAX has fewer (see
    :func:`host_device_environment`); called in-process (``main(argv)``), says how instead."""
    n_host = usable_cores() if args.host_devices is None else args.host_devices
    if n_host < 1:
        raise ValueError(f"--host-devices={n_host}: give a positive number of devices (1: one device)")
    env = host_device_environment(n_host)
    if env is None:
        return
    if args.argv is not None:
        # JAX started with one CPU device when jax-md was imported; the count is read only then
        sys.stdout.flush()
        sys.stderr.flush()
        os.execve(sys.executable, [sys.executable, "-m", "jaxmps.cli", *args.argv], env)
    print(f"jaxmps: running on one CPU device; to run {n_host} members at once start Python with "
          f"XLA_FLAGS={HOST_DEVICE_FLAG}={n_host}", file=sys.stderr)


def _cmd_sweep(args) -> int:
    _use_host_devices(args)
    import jax

    from .sweep import parse_grid, plot_sweep, sweep

    options = parse_sets(args.scene, args.set)
    if args.l0 is not None:
        options["l0"] = args.l0
    if bool(args.grid) == bool(args.samples):
        raise ValueError("give the members either as --grid NAME=VALUES (repeatable) or as --samples FILE.csv")
    if args.samples:
        import csv

        with open(args.samples, newline="") as fh:
            try:
                grid = [{k.strip(): float(v) for k, v in row.items()} for row in csv.DictReader(fh)]
            except (TypeError, ValueError):
                raise ValueError(f"--samples {args.samples}: every cell must be a number under a header of "
                                 f"parameter names") from None
    else:
        grid = dict(parse_grid(g) for g in args.grid)
    out = args.out or f"runs/{args.scene}-sweep"
    width = args.vmap_width
    if width not in ("auto", "all"):
        try:
            width = int(width)
        except ValueError:
            raise SystemExit(f"jaxmps sweep: --vmap-width={width!r}: give auto, all or a positive integer") from None
    rows = sweep(args.scene, grid, args.t_end, observables=args.observable, out_dir=out, batch_size=args.batch_size,
                 vmap_width=None if width == "all" else width, settle_speed=args.settle_speed, **options)
    plot_sweep(out, rows, list(grid) if isinstance(grid, dict) else list(grid[0]))
    print(f"jaxmps: {len(rows)} members on {len(jax.devices())} {jax.default_backend()} device(s) -> "
          f"{out}/sweep.csv, sweep.h5, sweep.png")
    return 0


def _cmd_calibrate(args) -> int:
    _use_host_devices(args)
    import jax

    if args.float64:
        jax.config.update("jax_enable_x64", True)
    from .calibrate import calibrate

    options = parse_sets(args.scene, args.set)
    if args.l0 is not None:
        options["l0"] = args.l0
    targets = {}
    for item in args.target:
        if "=" not in item:
            raise ValueError(f"--target {item!r}: write it as observable=value, e.g. --target repose_angle_deg=30")
        name, value = item.split("=", 1)
        try:
            targets[name.strip()] = float(value)
        except ValueError:
            raise ValueError(f"--target {item!r}: the value must be a number") from None
    out = args.out or f"runs/{args.scene}-calibration"
    # said before the work: the first iteration compiles and differentiates the rollout (minutes)
    members = f"{args.members} member" + "s" * (args.members != 1)
    print(f"jaxmps: calibrate {args.scene}: fit {', '.join(args.fit)} to {targets}, {members} -> {out}", flush=True)
    result = calibrate(args.scene, targets, args.fit, t_end=args.t_end, members=args.members, max_iter=args.max_iter,
                       tol=args.tol, method=args.method, jacobian=args.jacobian, verify=args.verify, out_dir=out, **options)
    print(f"jaxmps: {args.members} members split over {result.settings['devices']} "
          f"{result.settings['platform']} device(s)")
    print(f"jaxmps: fitted {result.fitted} in {result.iterations} iterations ({result.evaluations} evaluations, "
          f"{result.wall_time_s:.1f} s); {result.identifiability['message']}")
    print(f"jaxmps: wrote {out}/calibration.json and calibration.png")
    return 0 if result.converged or result.identifiability.get("identifiable") is False else 3


def _cmd_plot(args) -> int:
    from .plot import plot_run

    paths = plot_run(args.out, color_by=args.color_by, animation=not args.no_animation)
    print("jaxmps: wrote " + ", ".join(str(p) for p in (paths or [])))
    return 0


def _cmd_scenes(args) -> int:
    from .scenes import SCENES, scene_options
    from .spec import RESOLVED_BY_SCENE

    for name, fn in SCENES.items():
        print(f"{name}: {(fn.__doc__ or '').strip().splitlines()[0]}")
        for key, default in scene_options(name).items():
            resolved = f"  # {RESOLVED_BY_SCENE[key]}" if key in RESOLVED_BY_SCENE else ""
            print(f"    {key} = {default!r}{resolved}")
    return 0


def use_compilation_cache() -> str:
    """Points JAX's persistent compilation cache at ``$XDG_CACHE_HOME/jaxmps/jax-compilation`` (default
    ``~/.cache/...``) unless ``JAX_COMPILATION_CACHE_DIR`` is set (an empty value switches it off).

    A command's compile time (tens of seconds for a scene's rollout) is then paid once per scene, size and
    option set: a second run of the same command loads the compiled executables. The cache is keyed by
    the optimised graph, the compile options and the JAX version, so it never changes a result. The
    variable is set in the environment too, so a sweep that re-starts itself with more host devices
    shares it. Returns the folder ('' when off).
    """
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        os.environ["JAX_COMPILATION_CACHE_DIR"] = os.path.join(base, "jaxmps", "jax-compilation")
    folder = os.environ["JAX_COMPILATION_CACHE_DIR"]
    if folder:
        import jax

        jax.config.update("jax_compilation_cache_dir", folder)
    return folder


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command != "scenes":
        use_compilation_cache()
    # the command line as typed (a console script or python -m): a sweep may re-start with more host devices
    args.argv = sys.argv[1:] if argv is None else None
    try:
        return {"run": _cmd_run, "plot": _cmd_plot, "scenes": _cmd_scenes, "sweep": _cmd_sweep,
                "calibrate": _cmd_calibrate}[args.command](args)
    except ValueError as e:
        print(f"jaxmps: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
