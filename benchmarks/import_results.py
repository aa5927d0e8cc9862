"""One-off converter: the results measured with the current defaults, from the former result files and tables of
benchmarks/README.md, into the results files of the entry points (run once; git keeps it).

Each imported entry keeps its measurement date, machine, commit (where the former files or tables name one, else
"unknown") and command (output folders written as OUT).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from _common import RESULTS, Results

from drivepose.compare import summary_stats

OLD = RESULTS  # the former files sit beside the new ones until they are deleted
UNKNOWN = {"commit": "unknown", "dirty": None}
SNAPSHOT = {"commit": "079a93c710e4dc5ba35e8446f03e75ac3159f6f2", "dirty": False}
MAIN_612 = {"commit": "612a4963ba55eaa39e3bc3decdb92c7d79bab86d", "dirty": None}
IDLE_EPYC = {"cpu": "AMD EPYC", "cores": 2, "torch_threads": 2, "gpu": None}
SHARED_1T = {"cpu": None, "cores": 2, "torch_threads": 1, "gpu": None}
SHARED = {"cpu": None, "cores": 2, "torch_threads": None, "gpu": None}
MOISST_ACC = ".venv/bin/python benchmarks/moisst_accuracy.py"
HARNESS = ".venv/bin/python benchmarks/optimizers_accuracy.py --preset default --device cpu --out OUT"
SOAC_AS_DEFAULT = ("--set soac:photometric_init=true --set soac:photometric_refine=true "
                   "--set soac:photometric_refine_trajectory_lr=0.05 --set soac:photometric_refine_trajectory_prior=0.1 "
                   "--set soac:photometric_refine_trajectory_rotation_prior=0.1 --set soac:acceptance_check=true "
                   "--set soac:pose_warmup=1.0")


def read(name: str) -> list[dict[str, Any]]:
    return json.loads((OLD / name).read_text())


def stats_pair(before: list[float], after: list[float]) -> dict[str, Any]:
    return {"before": summary_stats(before), "after": summary_stats(after)}


def accuracy_config(method: str, seed: int, level: str, init: str = "original") -> dict[str, Any]:
    return {"method": method, "preset": "default", "seed": seed, "level": level, "init": init, "budget": "default",
            "overrides": []}


def from_moisst_accuracy(e: dict[str, Any]) -> dict[str, Any]:
    """A run of the former moisst_accuracy.py (its `compare`: position-aligned ATE per subsequence)."""
    b, a = e["before"], e["after"]
    cams = list(a["extrinsics"])
    sub_ids = [k for k in a["ate_m"] if k != "all"]
    return {
        "extrinsic_rotation_deg": stats_pair([b["extrinsics"][c]["rot_deg"] for c in cams],
                                             [a["extrinsics"][c]["rot_deg"] for c in cams]),
        "extrinsic_translation_cm": stats_pair([b["extrinsics"][c]["trans_cm"] for c in cams],
                                               [a["extrinsics"][c]["trans_cm"] for c in cams]),
        "per_camera": {c: {"rotation_deg": a["extrinsics"][c]["rot_deg"], "translation_cm": a["extrinsics"][c]["trans_cm"]}
                       for c in cams},
        "every_camera_better": e["summary"]["every_sensor_better"],
        "ate_cm": {"before": 100 * b["compare_ate_aligned_rmse_m"], "after": 100 * a["compare_ate_aligned_rmse_m"]},
        "ate_subsequences_cm": {"before": 100 * sum(b["ate_m"][k] for k in sub_ids) / len(sub_ids),
                                "after": 100 * sum(a["ate_m"][k] for k in sub_ids) / len(sub_ids)},
        "rpe_cm": {"before": b["rpe_cm"], "after": a["rpe_cm"]},
        "rig_spread_deg": 0.0, "rig_spread_cm": 0.0,
        "wall_s": e["wall_s"], "stage_wall_s": e["stage_wall_s"], "cpu_s": None, "peak_rss_mb": None,
        "peak_memory_mb": e["peak_memory_mb"], "device": e["device"],
    }


def from_harness(e: dict[str, Any]) -> dict[str, Any]:
    """A run of the former optimizers_accuracy.py (whole-drive ATE only, no stage times)."""
    b, a = e["before"], e["after"]
    cams = list(a["extrinsic"])
    mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
    record = e.get("record") or {}
    return {
        "extrinsic_rotation_deg": stats_pair([b["extrinsic"][c]["rot_deg"] for c in cams],
                                             [a["extrinsic"][c]["rot_deg"] for c in cams]),
        "extrinsic_translation_cm": stats_pair([b["extrinsic"][c]["trans_cm"] for c in cams],
                                               [a["extrinsic"][c]["trans_cm"] for c in cams]),
        "per_camera": {c: {"rotation_deg": a["extrinsic"][c]["rot_deg"], "translation_cm": a["extrinsic"][c]["trans_cm"]}
                       for c in cams},
        "every_camera_better": all(a["extrinsic"][c]["rot_deg"] < b["extrinsic"][c]["rot_deg"]
                                   and a["extrinsic"][c]["trans_cm"] < b["extrinsic"][c]["trans_cm"] for c in cams),
        "ate_cm": {"before": b["ate_cm"], "after": a["ate_cm"]},
        "image_rotation_deg": {"before": mean([v["rot_deg"] for v in b["per_image"].values()]),
                               "after": mean([v["rot_deg"] for v in a["per_image"].values()])},
        "image_translation_cm": {"before": mean([v["trans_cm"] for v in b["per_image"].values()]),
                                 "after": mean([v["trans_cm"] for v in a["per_image"].values()])},
        "rig_spread_deg": max(v["rot_deg"] for v in a["rig_spread"].values()),
        "rig_spread_cm": max(v["trans_cm"] for v in a["rig_spread"].values()),
        "wall_s": e["wall_s"], "stage_wall_s": {}, "cpu_s": None, "peak_rss_mb": None,
        "peak_memory_mb": record.get("peak_memory_mb"), "device": record.get("device"),
    }


def import_accuracy(results: Results) -> None:
    def put(config: dict[str, Any], numbers: dict[str, Any], date: str, machine: dict[str, Any],
            drivepose: dict[str, Any], command: str, note: str | None = None) -> None:
        results.put(config, numbers, note, date=date, machine=machine, drivepose=drivepose, command=command)

    for name, command in (("moisst_default_session11_seed0.json", f"{MOISST_ACC} --seeds 0 --out OUT"),
                          ("moisst_default_session11_seeds12.json", f"{MOISST_ACC} --seeds 1 2 --out OUT")):
        for e in read(name):
            put(accuracy_config("moisst", e["seed"], "2:0.2"), from_moisst_accuracy(e), "2026-12-20", IDLE_EPYC,
                UNKNOWN, command)
    (gt,) = read("moisst_default_ground_truth_session11_seed0.json")
    put(accuracy_config("moisst", 0, "2:0.2", "ground_truth"), from_moisst_accuracy(gt), "2026-12-20", IDLE_EPYC,
        UNKNOWN, f"{MOISST_ACC} --seeds 0 --init ground_truth --out OUT",
        "the acceptance test returned the exact input poses")
    large = f"{MOISST_ACC} --seeds 0 1 2 --scene-set extrinsic_rotation_deg=5 --scene-set extrinsic_translation_m=0.5 " \
            "--out OUT"
    for e in read("moisst_default_5deg50cm_session11.json"):
        if e["seed"] != 0:
            put(accuracy_config("moisst", e["seed"], "5:0.5"), from_moisst_accuracy(e), "2026-12-20", IDLE_EPYC,
                UNKNOWN, large)
    (baseline,) = read("optimizers_default_moisst_baseline_session12.json")
    put(accuracy_config("moisst", 0, "5:0.5"), from_harness(baseline), "2026-12-20", IDLE_EPYC, SNAPSHOT,
        f"{HARNESS} --seeds 0 --levels 5:0.5 --methods moisst",
        "a second run of this configuration that day gave the same errors")
    soac = [("optimizers_default_soac_pipeline_small.json", "--seeds 0 1 2 --levels 2:0.2"),
            ("optimizers_default_soac_pipeline_warmup1.0_seed0.json", "--seeds 0 --levels 5:0.5"),
            ("optimizers_default_soac_pipeline_large_seeds12.json", "--seeds 1 2 --levels 5:0.5")]
    for name, args in soac:
        for e in read(name):
            put(accuracy_config("soac", e["seed"], e["level"]), from_harness(e), "2026-12-20", IDLE_EPYC, SNAPSHOT,
                f"{HARNESS} {args} --methods soac {SOAC_AS_DEFAULT}",
                "run with explicit overrides that equal SOAC's current defaults")
    nerfacto = [("optimizers_default_nerfacto_fulldefault_seed0.json", "--seeds 0 --levels 2:0.2 5:0.5", SNAPSHOT),
                ("optimizers_default_nerfacto_fulldefault_small_seed1.json", "--seeds 1 --levels 2:0.2", SNAPSHOT),
                ("optimizers_default_nerfacto_fulldefault_small_seed2.json", "--seeds 2 --levels 2:0.2", MAIN_612)]
    for name, args, commit in nerfacto:
        for e in read(name):
            put(accuracy_config("nerfacto", e["seed"], e["level"]), from_harness(e), "2026-12-20", IDLE_EPYC, commit,
                f"{HARNESS} {args} --methods nerfacto")
    for e in read("optimizers_default_kiss_icp_default_smooth.json"):
        put(accuracy_config("kiss-icp", e["seed"], e["level"]), from_harness(e), "2026-12-17", SHARED_1T, UNKNOWN,
            "OMP_NUM_THREADS=1 .venv/bin/python benchmarks/optimizers_accuracy.py --preset default --seeds 0 1 2 "
            "--levels 2:0.2 5:0.5 --methods kiss-icp --set kiss-icp:threads=1 --device cpu --out OUT",
            "kiss-icp ran with threads=1 (its thread count does not change its result)")


def metric(values: list[float] | None, spearman: float | None, best: bool = True, monotonic: bool = True) -> dict:
    return {"values": values, "ground_truth_best": best, "monotonic": monotonic, "spearman": spearman}


def geometric_sensitivity() -> dict[str, Any]:
    names = ("reprojection", "track-length", "p2m", "prec")

    def unit(ext: list[list[float]], ext_rho: list[float], traj: list[list[float] | None], traj_rho: list[float]):
        return {"extrinsic": {m: metric(v, r) for m, v, r in zip(names, ext, ext_rho)},
                "trajectory": {m: metric(v, r) for m, v, r in zip(names, traj, traj_rho)}}

    units = {
        "all": unit([[0.518, 0.653, 0.763, 0.880], [8.48, 8.36, 7.76, 7.23], [0.197, 0.222, 0.259, 0.349],
                     [0.611, 0.556, 0.460, 0.323]], [0.93, -1.00, 0.96, -0.96],
                    [[0.518, 0.664, 0.890, 1.321], [8.48, 8.44, 8.28, 7.46], [0.197, 0.225, 0.242, 0.294],
                     [0.611, 0.584, 0.522, 0.375]], [1.00, -0.96, 0.96, -0.93]),
        "000": unit([[0.528, 0.650, 0.748, 0.848], [8.12, 8.05, 7.51, 7.03], [0.247, 0.267, 0.293, 0.381],
                     [0.583, 0.547, 0.462, 0.319]], [0.96, -0.96, 1.00, -1.00],
                    [[0.528, 0.676, 0.906, 1.343], None, [0.247, 0.266, 0.291, 0.359], None], [1.00, -0.96, 0.96, -0.89]),
        "001": unit([[0.450, 0.588, 0.700, 0.831], [7.52, 7.43, 6.96, 6.54], [0.182, 0.211, 0.253, 0.327],
                     [0.644, 0.579, 0.456, 0.339]], [0.93, -1.00, 0.96, -0.96],
                    [[0.450, 0.597, 0.823, 1.269], None, [0.182, 0.203, 0.224, 0.281], None], [0.93, -1.00, 0.89, -0.93]),
    }
    return {"levels": [0.0, 0.5, 1.0, 2.0], "series_at_level_1": {"extrinsic": [1.0, 0.1], "trajectory": [0.2, 0.05]},
            "units": units, "pooled_spearman": {"reprojection": 0.55, "track-length": -0.87, "p2m": 0.81, "prec": -0.88}}


def nvs(values: dict[str, list[float]], rho: dict[str, float], unit: str, series: str) -> dict[str, Any]:
    return {"levels": [0.0, 0.5, 1.0, 2.0], "series_at_level_1": {series: [1.0, 0.1] if series == "extrinsic" else [0.2, 0.05]},
            "units": {unit: {series: {m: metric(v, rho[m]) for m, v in values.items()}}}, "pooled_spearman": {}}


def import_selection(results: Results) -> None:
    old = ".venv/bin/python benchmarks/metrics_sensitivity.py"
    geometric = ["reprojection", "track-length", "p2m", "prec"]
    results.put({"question": "sensitivity", "preset": "default", "seed": 0, "metrics": geometric, "metric_overrides": [],
                 "series": ["extrinsic", "trajectory"], "draws": 2}, geometric_sensitivity(),
                "unit `all` is the whole scene; the true error counted camera images only; every single draw was "
                "worse than ground truth and monotonic in the level on every metric and unit; the pooled Spearman is "
                "over the whole scene's 13 pose sets",
                date="2026-12-14", machine=SHARED, drivepose=UNKNOWN, command=f"{old} --preset default --seeds 2 --fresh")
    nvs_names = ["psnr", "ssim", "lpips"]
    fit = ["iterations=300", "camera_rays=1024", "lidar_rays=1024"]
    tiny_overrides = [f"{m}.{o}" for o in fit for m in nvs_names] + ["lpips.backbone.pnet_rand=true"]
    tiny_command = (f"{old} --preset tiny --seeds {{draws}} --series {{series}} --metrics psnr,ssim,lpips --units all "
                    "--nvs-set iterations=300 --nvs-set camera_rays=1024 --nvs-set lidar_rays=1024 "
                    "--set lpips.lpips_pnet_rand=true")
    random_lpips = "lpips with a random backbone (a plumbing check: the AlexNet weights were not on the machine)"
    results.put({"question": "sensitivity", "preset": "tiny", "seed": 0, "metrics": nvs_names,
                 "metric_overrides": tiny_overrides, "series": ["extrinsic"], "draws": 2},
                nvs({"psnr": [24.12, 23.47, 23.04, 22.21], "ssim": [0.709, 0.680, 0.647, 0.587],
                     "lpips": [0.0177, 0.0192, 0.0209, 0.0243]}, {"psnr": -0.93, "ssim": -0.96, "lpips": 0.96},
                    "all", "extrinsic"),
                f"whole scene; {random_lpips}", date="2026-12-15", machine=SHARED_1T, drivepose=UNKNOWN,
                command=tiny_command.format(draws=2, series="extrinsic"))
    results.put({"question": "sensitivity", "preset": "tiny", "seed": 0, "metrics": nvs_names,
                 "metric_overrides": tiny_overrides, "series": ["trajectory"], "draws": 1},
                nvs({"psnr": [24.12, 23.42, 22.75, 21.97], "ssim": [0.709, 0.671, 0.639, 0.574],
                     "lpips": [0.0177, 0.0203, 0.0235, 0.0268]}, {"psnr": -1.0, "ssim": -1.0, "lpips": 1.0},
                    "all", "trajectory"),
                f"whole scene; {random_lpips}", date="2026-12-15", machine=SHARED_1T, drivepose=UNKNOWN,
                command=tiny_command.format(draws=1, series="trajectory"))
    results.put({"question": "sensitivity", "preset": "default", "seed": 0, "metrics": nvs_names,
                 "metric_overrides": [f"{m}.iterations=300" for m in nvs_names] + ["lpips.backbone.pnet_rand=true"],
                 "series": ["extrinsic"], "draws": 1},
                nvs({"psnr": [21.28, 20.75, 20.19, 19.44], "ssim": [0.635, 0.597, 0.563, 0.520],
                     "lpips": [0.0352, 0.0386, 0.0431, 0.0496]}, {"psnr": -1.0, "ssim": -1.0, "lpips": 1.0},
                    "001", "extrinsic"),
                f"subsequence 001 only; {random_lpips}", date="2026-12-15", machine=SHARED_1T, drivepose=UNKNOWN,
                command=f"{old} --preset default --seeds 1 --series extrinsic --metrics psnr,ssim,lpips --units 001 "
                        "--nvs-set iterations=300 --set lpips.lpips_pnet_rand=true")
    candidates = ["original", "kiss-smooth", "extrinsic-1x-s0", "trajectory-1x-s0"]
    winner = {"winner": "trajectory-1x-s0", "truly_best": "trajectory-1x-s0", "decided_by": "votes"}
    means = {"reprojection": [0.865, 0.805, 0.749, 0.867], "track-length": [6.74, 6.77, 7.34, 7.65],
             "p2m": [0.297, 0.278, 0.283, 0.262], "prec": [0.400, 0.425, 0.427, 0.527]}
    results.put({"question": "vote", "preset": "default", "seed": 0, "metrics": geometric, "metric_overrides": [],
                 "candidates": candidates},
                {"candidates": candidates, "subsequences": {"000": winner, "001": winner},
                 "vote_accuracy": {"hits": 2, "total": 2, "rate": 1.0},
                 "metric_accuracy": {"reprojection": {"hits": 0, "total": 2}, "track-length": {"hits": 2, "total": 2},
                                     "p2m": {"hits": 1, "total": 2}, "prec": {"hits": 2, "total": 2}},
                 "mean_values": {m: dict(zip(candidates, v)) for m, v in means.items()},
                 "true_error_m": dict(zip(candidates, [0.313, 0.311, 0.149, 0.068])),
                 "spearman": {"reprojection": 0.48, "track-length": -0.83, "p2m": 0.54, "prec": -0.90},
                 "bench_wall_s": 34.5},
                "kiss-smooth is kiss-icp with the smooth anchor and a 0.2 s window; extrinsic-1x-s0 and "
                "trajectory-1x-s0 are ground truth with every camera off by 1 deg / 10 cm and every rig pose off by "
                "0.2 deg / 5 cm", date="2026-12-14", machine=SHARED, drivepose=UNKNOWN,
                command="drivepose bench SCENE --poses original,kiss-smooth=kiss-icp,extrinsic-1x-s0,trajectory-1x-s0 "
                        "--optimizer-set kiss-smooth.anchor=smooth --optimizer-set kiss-smooth.anchor_window_s=0.2 "
                        "--optimizer-set kiss-smooth.threads=1 --metrics reprojection,track-length,p2m,prec --out OUT")


def import_speed(results: Results) -> None:
    old = ".venv/bin/python benchmarks/bench_scaleout.py"
    for name, preset, command in (("bench_scaleout_tiny.json", "tiny", f"{old} --preset tiny --runs sequential "
                                   "process-1 process-2 ray-2"),
                                  ("bench_scaleout_default.json", "default", f"{old} --scene SCENE --runs process-1 "
                                   "process-2 sequential --json OUT")):
        doc = json.loads((OLD / name).read_text())
        first = doc["runs"][0]["wall_s"]
        runs = {r["run"]: {"wall_s": r["wall_s"], "metric_jobs": r["metric_jobs"], "computed": r["computed"],
                           "speedup": first / r["wall_s"],
                           "max_relative_difference": max(r["max_relative_difference_to_first"].values(), default=0.0)}
                for r in doc["runs"]}
        results.put({"question": "scaleout", "preset": preset, "seed": 0, "metrics": doc["metrics"].split(","),
                     "metric_overrides": [], "runs": [r["run"] for r in doc["runs"]]},
                    {"pose_sets": doc["pose_sets"].split(",") + ["ground_truth"], "cores": doc["cores"], "runs": runs},
                    "measured beside other jobs, so the ratios are indicative, and with an earlier executor that ran "
                    "the first batch of metric jobs (the COLMAP features) alone before the others",
                    date="2026-12-15", machine=SHARED, drivepose=UNKNOWN, command=command)
    (moisst,) = read("moisst_default_session11_seed0.json")
    stage = {"question": "stages", "preset": "default", "seed": 0, "level": "2:0.2", "budget": "default",
             "overrides": []}
    results.put({**stage, "method": "moisst", "threads": "auto"},
                {"wall_s": moisst["wall_s"], "process_wall_s": None, "cpu_s": None, "peak_rss_mb": None,
                 "peak_memory_mb": moisst["peak_memory_mb"], "stage_wall_s": moisst["stage_wall_s"]},
                "the two subsequences' calibration and trajectory stages ran side by side in two worker processes",
                date="2026-12-20", machine=IDLE_EPYC, drivepose=UNKNOWN, command=f"{MOISST_ACC} --seeds 0 --out OUT")
    for name, method, commit, args in (
            ("optimizers_default_soac_pipeline_small.json", "soac", SNAPSHOT, f"--methods soac {SOAC_AS_DEFAULT}"),
            ("optimizers_default_nerfacto_fulldefault_seed0.json", "nerfacto", SNAPSHOT, "--methods nerfacto")):
        e = next(e for e in read(name) if e["seed"] == 0 and e["level"] == "2:0.2")
        results.put({**stage, "method": method, "threads": "auto"},
                    {"wall_s": e["wall_s"], "process_wall_s": None, "cpu_s": None, "peak_rss_mb": None,
                     "peak_memory_mb": (e.get("record") or {}).get("peak_memory_mb"), "stage_wall_s": {}},
                    "total only: the former benchmark did not keep the stage times",
                    date="2026-12-20", machine=IDLE_EPYC, drivepose=commit,
                    command=f"{HARNESS} --seeds 0 --levels 2:0.2 {args}")


def import_demo(results: Results) -> None:
    quick = {"wall_s": 82.0, "cpu_s": None, "peak_rss_mb": None,
             "timings_s": {"convert_s": 2.0, "optimize_s": 53.0, "bench_s": 25.0, "total_s": 82.0},
             "true_error_m": {"original": 0.305, "kiss-icp": 0.307, "moisst": 0.127, "nerfacto": 0.308, "soac": 0.125},
             "extrinsic_rotation_deg": {"soac": 0.44},
             "vote": {"000": {"winner": "soac", "truly_best": None}, "001": {"winner": "moisst", "truly_best": None}},
             "vote_accuracy": {"hits": 1, "total": 2, "rate": 0.5}, "skipped": [], "metric_results": None}
    results.put({"budget": "quick", "executor": "process", "workers": None, "resumed": False}, quick,
                None, date="2026-12-20", machine=IDLE_EPYC, drivepose=UNKNOWN,
                command="time drivepose demo --quick --out OUT")
    full = {"wall_s": 980.0, "cpu_s": 1361.0, "peak_rss_mb": None,
            "timings_s": {"convert_s": 27.0, "optimize_s": 444.0, "bench_s": 505.0, "total_s": 980.0},
            "true_error_m": {"original": 0.313, "kiss-icp": 0.311, "moisst": 0.204, "nerfacto": 0.301, "soac": 0.218},
            "extrinsic_rotation_deg": {"moisst": 0.77},
            "vote": {"000": {"winner": "soac", "truly_best": "moisst"}, "001": {"winner": "moisst", "truly_best": "moisst"}},
            "vote_accuracy": {"hits": 1, "total": 2, "rate": 0.5}, "skipped": [], "metric_results": None}
    results.put({"budget": "full", "executor": "process", "workers": None, "resumed": False}, full,
                "with MOISST's and SOAC's former defaults (field stages only, MOISST at 400 + 80 iterations); the "
                "bench stage ran beside other jobs",
                date="2026-12-17", machine=SHARED, drivepose=UNKNOWN, command="time nice -n 19 drivepose demo --out OUT")


def main() -> None:
    import_accuracy(Results(RESULTS / "accuracy.json", "accuracy"))
    import_selection(Results(RESULTS / "selection.json", "selection"))
    import_speed(Results(RESULTS / "speed.json", "speed"))
    import_demo(Results(RESULTS / "demo_timing.json", "demo_timing"))


if __name__ == "__main__":
    main()
