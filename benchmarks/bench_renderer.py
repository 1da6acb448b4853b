"""Frames per second of the NavWorld renderer on one CPU core.

Pins the process to one core and every thread pool (OpenMP/BLAS, OpenCV,
torch) to one thread before measuring, renders batches of random free poses
in several worlds after a warm-up, and prints frames/s. Target: >= 500 fps at
64x64.

Usage::

    python benchmarks/bench_renderer.py [--resolution 64] [--batch 64] [--seconds 3] [--json PATH]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from pijepa_trl.configuration import check_output_file  # noqa: E402


def pin_one_core() -> int | None:
    """Pin this process to one CPU core (Linux); returns the core or None."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return core


def one_thread_libraries() -> None:
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:
        pass
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def random_poses(world, rng, n: int) -> np.ndarray:
    cells = world.free_cells()
    pick = cells[rng.integers(len(cells), size=n)]
    xy = pick[:, ::-1] + rng.uniform(0.2, 0.8, size=(n, 2))
    return np.concatenate((xy, rng.uniform(-np.pi, np.pi, size=(n, 1))), axis=1)


def measure(
    resolution: int, batch: int, seconds: float, worlds: int = 4, fov: float = 90.0
) -> dict:
    from pijepa_trl.navworld import Renderer, RendererConfig, make_world

    renderer = Renderer(config=RendererConfig(resolution=resolution, fov_deg=fov))
    rng = np.random.default_rng(0)
    scenes = [make_world(2 * i) for i in range(worlds)]
    batches = [(w, random_poses(w, rng, batch)) for w in scenes]
    for w, p in batches:  # warm-up
        renderer.render(w, p)
    frames, t0, c0 = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - t0 < seconds:
        for w, p in batches:
            renderer.render(w, p)
            frames += len(p)
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    # Wall-clock fps is what a user sees; CPU-time fps discounts other processes sharing the core.
    return {
        "resolution": resolution,
        "batch": batch,
        "frames": frames,
        "seconds": elapsed,
        "cpu_seconds": cpu,
        "fps": frames / elapsed,
        "fps_cpu_time": frames / max(cpu, 1e-9),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--resolution", type=int, default=64)
    parser.add_argument("--batch", type=int, default=64, help="robots rendered per call")
    parser.add_argument("--seconds", type=float, default=3.0, help="measuring time per setting")
    parser.add_argument("--fov", type=float, default=90.0)
    parser.add_argument("--json", default=None, help="also write the results as JSON to this path")
    args = parser.parse_args(argv)
    if args.resolution < 1 or args.batch < 1 or not args.seconds > 0:
        parser.error("expected --resolution >= 1, --batch >= 1 and --seconds > 0")
    try:
        check_output_file(args.json, "--json")
    except ValueError as e:
        parser.error(str(e))
    core = pin_one_core()
    one_thread_libraries()
    results = [measure(args.resolution, args.batch, args.seconds, fov=args.fov)]
    if args.batch != 1:
        results.append(measure(args.resolution, 1, min(args.seconds, 2.0), fov=args.fov))
    for r in results:
        print(
            f"renderer {r['resolution']}x{r['resolution']} batch {r['batch']:4d}: "
            f"{r['fps']:8.1f} frames/s (wall), {r['fps_cpu_time']:8.1f} frames/s (CPU time)"
        )
    report = {
        "benchmark": "navworld_renderer",
        "core": core,
        "threads": 1,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
        "results": results,
        "target_fps_64": 500,
    }
    if args.json:
        from pijepa_trl.io import atomic_write_json

        atomic_write_json(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
