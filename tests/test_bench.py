"""tools/bench.py: the report and summaries are built from the measured numbers (synthetic input,
no tracker run)."""
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from tools import bench  # noqa: E402


def _frame(f, drift, iou_min, si=0, to_gt=0.002, from_gt=0.003, secs=1.5):
    d = {"frame": f, "to_gt": to_gt, "from_gt": from_gt, "sd": (to_gt + from_gt) / 2,
         "iou_min": iou_min, "iou_mean": iou_min + 0.01, "self_intersections": si,
         "seconds": secs, "stage_seconds": {"deform": 1.0, "motion_flow": 0.25}}
    if drift is not None:
        d.update(drift_mean=drift, drift_max=3 * drift)
    return d


def _results():
    tr = [_frame(0, 0.001, 0.97), _frame(1, 0.004, 0.96), _frame(2, 0.0123, 0.9412, si=2)]
    vh = [_frame(f, None, 0.99) for f in range(3)]
    st = [_frame(f, 0.02 * f, 0.8 - 0.1 * f) for f in range(3)]
    cap = {"cameras": 8, "resolution": [320, 240], "frames": [0, 1, 2], "height": 1.5,
           "gt_vertices": 100, "gt_motion": {"mean": 0.0153, "max": 0.036},
           "gt_motion_per_frame": [None, 0.015, 0.016], "command": "./emc bench --captures toy",
           "methods": {
               "tracker": {"frames": tr, "summary": bench.summarize_method(tr[1:], {
                   "vertices": 500, "topology_constant": True, "texture_error": 12.34,
                   "seconds_per_frame_median": 1.5, "stage_seconds_median": {"deform": 1.0},
                   "peak_memory_mb": 321.0, "frames_done": 3, "frames_asked": 3})},
               "visual_hull": {"frames": vh, "summary": bench.summarize_method(vh, {"topology_constant": False})},
               "static": {"frames": st, "summary": bench.summarize_method(st, {"topology_constant": True})}},
           "legs": {"z_cut": 0.7, "frames": [
               {"frame": 0, "gt_gap": 0.1, "hull_components": 2, "track_components": 2, "track_gap": 0.09},
               {"frame": 1, "gt_gap": 0.001, "hull_components": 1, "track_components": 2, "track_gap": 0.004},
               {"frame": 2, "gt_gap": 0.001, "hull_components": 1, "track_components": 1, "track_gap": 0.0}]},
           "flow": {"pairs": [[0, 1], [1, 2]], "tolerance_voxels": 0.15, "parts": {
               "sleeve": {"motion": 0.0128, "plain": 0.0367, "support": 0.0115, "supported": 0.38}}}}
    variants = {"full model": {"texture_error": 9.82, "silhouette_error": 0.02, "iou_min": 0.96,
                               "drift_mean_mean": 0.003, "drift_max_worst": 0.01,
                               "self_intersections_max": 0, "frames_done": 5, "error": None,
                               "drift_per_frame": [0.001, 0.003], "iou_per_frame": [0.97, 0.96]},
                "alpha = 0": {"texture_error": 10.5, "silhouette_error": 0.03, "frames_done": 5,
                              "drift_per_frame": [0.001, 0.004], "iou_per_frame": [0.97, 0.95]},
                "beta = 0": {"texture_error": 9.9, "silhouette_error": 0.01, "frames_done": 3,
                             "error": "frame 3: diverged", "drift_per_frame": [0.001],
                             "iou_per_frame": [0.9]},
                "Eq. (14) off": {"texture_error": 10.20, "silhouette_error": 0.02, "frames_done": 5,
                                 "drift_per_frame": [0.001, 0.002], "iou_per_frame": [0.97, 0.96]}}
    return {"machine": {"hostname": "box", "cpu": "Toy CPU", "cores": 2, "load_average": [1.0, 1.0, 1.0]},
            "command": "./emc bench", "seconds": 123.4,
            "captures": {"toy": cap},
            "ablations": {"capture": "toy", "frames": [0, 1, 2, 3, 4], "variants": variants,
                          "command": "./emc bench --ablation-capture toy"},
            "speed": {"skipped": "the scale capture is not rendered"}}


def test_summary_takes_worst_frames():
    fr = [_frame(0, 0.001, 0.97), _frame(1, 0.004, 0.93, si=3)]
    s = bench.summarize_method(fr)
    assert s["drift_mean_worst"] == pytest.approx(0.004)
    assert s["drift_mean_mean"] == pytest.approx(0.0025)
    assert s["drift_max_worst"] == pytest.approx(0.012)
    assert s["iou_min"] == pytest.approx(0.93)
    assert s["self_intersections_max"] == 3
    assert s["silhouette_error"] == pytest.approx(np.mean([1 - 0.98, 1 - 0.94]))


def test_report_holds_the_given_numbers():
    md = bench.build_report(_results())
    assert "host `box`, CPU Toy CPU, 2 logical cores" in md
    assert "took 123 s" in md
    # tracker row: mean of the per-frame drift means over frames 1-2, worst frame, worst max
    assert "| tracker (full model) | 0.82 % (1.23 %) | 3.69 % |" in md
    assert "| per-frame visual hull | n/a (no correspondence) |" in md
    # acceptance lines computed from the frames, not typed
    assert "worst 1.23 % -> **FAIL**" in md
    assert "min 0.9412 -> **FAIL**" in md
    assert "max 2 -> **FAIL**" in md
    assert "texture error 12.34" in md
    assert "reproduce: `./emc bench --captures toy`" in md
    assert "| 2 | 1.60 % | 1.23 % | 3.69 % |" in md      # per-frame row with the GT motion
    # legs: the hull fuses at frames 1 and 2, the tracker keeps them apart at frame 1 only
    assert "frames [1, 2]; at 1 of those 2 frames" in md
    # ablations and the paper's claims
    assert "| beta = 0 |" in md and "| 3 (stopped) |" in md
    assert "| full model |" in md and "| 5 |" in md
    assert "9.82 (full) vs 10.5 (alpha = 0) -> **reproduces**" in md
    assert "0.02 (full) vs 0.01 (beta = 0) -> **does not reproduce**" in md
    assert "9.82 (full) vs 10.2 (Eq. (14) off) -> **reproduces**" in md
    assert "Skipped: the scale capture is not rendered" in md
    # the motion-flow table
    assert "frame pairs 0->1, 1->2" in md and "0.15 voxels" in md
    assert "| sleeve | 1.28 % | 3.67 % | 1.15 % | 38 % |" in md


def test_drift_by_part_table_is_built_from_the_frames():
    res = _results()
    cap = next(iter(res["captures"].values()))
    tr = cap["methods"]["tracker"]["frames"]
    body = [0.001, 0.003, 0.002]                  # worst at frame 1, not the last
    sleeve = [0.004, 0.008, 0.02]
    for d, b, sl in zip(tr, body, sleeve):
        d["drift_by_part"] = {"body": {"vertices": 400, "mean": b, "across": b / 2, "along": b / 3},
                              "sleeve": {"vertices": 100, "mean": sl, "across": sl / 4, "along": sl / 2}}
        d["drift_across"], d["drift_along"] = 0.0011, 0.0022
    md = bench.build_report(res)
    assert "| body | 400 | 0.10 % | 0.30 % (frame 1) | 0.20 % | 0.10 % | 0.07 % |" in md
    assert "| sleeve | 100 | 0.40 % | 2.00 % (frame 2) | 2.00 % | 0.50 % | 1.00 % |" in md
    assert "| all | 500 | 0.10 % | 1.23 % (frame 2) | 1.23 % | 0.11 % | 0.22 % |" in md
    # frames scored without parts (an old results file) give no table
    for d in tr:
        del d["drift_by_part"]
    assert "Drift by ground-truth part" not in bench.build_report(res)


def test_each_section_names_the_machine_it_ran_on():
    run = bench._run_info(12.0)
    assert run["host"] and run["cpu"] and run["cores"] >= 1
    line = bench._section_run({"run": run, "command": "./emc bench"})
    assert f"on `{run['host']}` ({run['cpu']}" in line and f"{run['cores']} logical cores)" in line
    # the CPU's family and model and numpy's SIMD target tell apart hosts of one name
    run.update(cpu="AMD EPYC", cpu_id="family 26 model 2", simd="AVX512_SKX")
    line = bench._section_run({"run": run, "command": "./emc bench"})
    assert ("(AMD EPYC, family 26 model 2, numpy SIMD AVX512_SKX, "
            f"{run['cores']} logical cores)") in line
    # sections stored before those were recorded name what they have
    older = {k: v for k, v in run.items() if k not in ("cpu_id", "simd")}
    assert f"(AMD EPYC, {run['cores']} logical cores)" in bench._section_run(
        {"run": older, "command": "./emc bench"})
    # a section stored before the machine was recorded says nothing about it
    old = {k: v for k, v in run.items() if k not in ("host", "cpu", "cores")}
    assert " on `" not in bench._section_run({"run": old, "command": "./emc bench"})


def test_report_survives_json_round_trip(tmp_path):
    """results.json turns NaN into null and back; the report reads n/a, not 'nan'."""
    import json

    r = _results()
    r["captures"]["toy"]["methods"]["tracker"]["summary"]["texture_error"] = float("nan")
    p = tmp_path / "results.json"
    bench._save(r, p)
    back = bench._denull(json.loads(p.read_text()))
    md = bench.build_report(back)
    assert "texture error n/a" in md
    assert "nan" not in md.lower().replace("nanmean", "")


def test_plots_written(tmp_path):
    pytest.importorskip("matplotlib")
    paths = bench.write_plots(_results(), tmp_path)
    names = sorted(p.name for p in paths)
    assert names == ["ablations_drift.png", "toy_drift.png", "toy_iou.png"]
    assert all(p.stat().st_size > 1000 and p.read_bytes()[:4] == b"\x89PNG" for p in paths)


def test_components_below_counts_legs():
    from elastic_mesh_capture.core.mesh import icosphere

    V, F = icosphere(2, 0.1)
    V2 = np.vstack([V + [0.3, 0, 0], V - [0.3, 0, 0]])
    F2 = np.vstack([F, F + len(V)]).astype(np.int32)
    assert bench.components_below(V2, F2, 1.0) == 2
    assert bench.components_below(V2, F2, -1.0) == 0


def test_speed_report_judges_each_vertex_count_against_its_target():
    def run(nv, secs, mem):
        return {"vertices": nv, "requested_vertices": nv, "cameras": 15, "resolution": [1024, 768],
                "frames": 3, "initial_seconds": 20.0, "seconds_per_frame": secs,
                "seconds_per_frame_median": float(np.median(secs)), "peak_memory_mb": mem,
                "target_seconds": bench.SPEED_TARGETS[nv], "stage_seconds_median": {"deform": 1.0}}

    r = _results()
    r["speed"] = {"runs": [run(15000, [2.5, 2.9], 900.0), run(35000, [12.0, 11.0], 5000.0)]}
    md = bench.build_report(r)
    assert "**2.7 s per tracked frame** (median; frames 2.5, 2.9) -> **PASS** (target <= 3 s)" in md
    assert "**11.5 s per tracked frame** (median; frames 12.0, 11.0) -> **FAIL** (target <= 10 s)" in md
    assert "peak memory 900 MiB -> **PASS**" in md and "peak memory 5000 MiB -> **FAIL**" in md
    assert "CPU time" not in md                       # runs from before cpu_seconds existed
    # the process's CPU time per frame, and how many cores that kept busy
    r["speed"]["run"] = {"cores": 2}
    r["speed"]["runs"][0]["cpu_seconds_per_frame_median"] = 4.05
    md = bench.build_report(r)
    assert "(every thread, the read-ahead included; median): 4.0 s, so 1.50 of the machine's 2 " \
           "cores were busy" in md


def test_repeated_speed_runs_are_merged_into_medians_over_every_frame():
    def worker(secs, init, mem, deform, cpu):
        return {"vertices": 14723, "cameras": 15, "resolution": [1024, 768], "frames": 4,
                "initial_seconds": init, "seconds_per_frame": secs, "peak_memory_mb": mem,
                "seconds_per_frame_median": float(np.median(secs)),
                "frame_diagnostics": [{"stage_seconds": {"deform": d}, "cpu_seconds": c,
                                       "read_ahead_seconds": 1.0} for d, c in zip(deform, cpu)]}

    r = bench.merge_speed_runs([worker([5.2, 5.1, 4.8], 35.0, 1900.0, [3.0, 3.1, 2.9], [8, 8, 7]),
                                worker([4.0, 4.4, 4.2], 33.0, 1950.0, [2.0, 2.2, 2.1], [6, 7, 6])])
    assert r["seconds_per_frame_median"] == pytest.approx(4.6)      # of all six frames
    assert r["seconds_per_frame_runs"] == [[5.2, 5.1, 4.8], [4.0, 4.4, 4.2]]
    assert r["initial_seconds"] == pytest.approx(34.0) and r["peak_memory_mb"] == 1950.0
    assert r["stage_seconds_median"]["deform"] == pytest.approx(2.55)
    assert r["cpu_seconds_per_frame_median"] == pytest.approx(7.0)
    assert "frame_diagnostics" not in r and r["runs"] == 2
    r.update(requested_vertices=15000, target_seconds=3.0)
    res = _results()
    res["speed"] = {"runs": [r], "run": {"cores": 2}}
    md = bench.build_report(res)
    assert ("2 runs of 4 frames (a process per run, the vertex counts taking turns; a run's first "
            "frame is the initial mesh): initial mesh 34.0 s (median; runs 35.0, 33.0), **4.6 s per "
            "tracked frame** (median of the 6 tracked frames; run 1: 5.2, 5.1, 4.8; run 2: 4.0, "
            "4.4, 4.2) -> **FAIL** (target <= 3 s); peak memory (the highest of the runs) 1950 MiB") in md


def test_sensitivity_tracks_from_jittered_starts_and_reports_the_spread(monkeypatch):
    V0 = np.random.default_rng(0).normal(size=(50, 3))
    F = np.zeros((1, 3), np.int32)
    starts = []

    def fake_tracker(data, frames, settings, resume=None, log=None):
        starts.append(resume)
        # a "track" whose drift is the start's offset from V0, amplified
        off = float(np.abs(resume["V"] - V0).mean())
        return {"V": [resume["V"] + k * off for k in range(len(frames))], "error": None}

    def fake_metrics(V, F, data, f, binding, intersections=True):
        return {"drift_mean": float(np.abs(V - V0).mean()) * 1e3,
                "iou_min": 0.9 if f == 0 else 0.97 - 0.001 * f}

    monkeypatch.setattr(bench, "run_tracker", fake_tracker)
    monkeypatch.setattr(bench, "frame_metrics", fake_metrics)

    class Data:
        name = "toy"
        F_gt = "gt faces"

        def gt(self, f):
            return ("gt", f)

    class Binding:                      # ties every vertex to a point 0.05 off V0 (frame 0)
        def points(self, G, F_gt):
            assert G == ("gt", 0) and F_gt == "gt faces"
            return V0 + 0.05

    full = {"frames": [0, 1, 2], "F": F, "V": [V0, V0, V0], "binding": Binding()}
    sens = bench.bench_sensitivity({"toy": (Data(), full)}, None, seeds=(1, 2), sigma=1e-3,
                                   log=lambda *a: None)
    # one jittered start per seed, different from each other, of the asked size, reproducible
    assert len(starts) == 3 and not np.array_equal(starts[0]["V"], starts[1]["V"])
    for s, seed in zip(starts, (1, 2)):
        assert np.std(s["V"] - V0) == pytest.approx(1e-3, rel=0.2)
        assert s["V_prev"] is s["V"] and s["frame"] == 0
        np.testing.assert_array_equal(s["V"], bench.jittered_start(V0, F, 0, seed, 1e-3)["V"])
    # then one from the frame-0 mesh moved onto the ground truth it is tied to
    np.testing.assert_array_equal(starts[2]["V"], V0 + 0.05)
    assert starts[2]["rest"] is starts[2]["V"] and starts[2]["frame"] == 0
    rows = sens["captures"]["toy"]["rows"]
    assert list(rows) == ["unjittered", "seed 1", "seed 2", bench.TRUTH_ROW]
    assert rows["unjittered"]["drift_worst"] == 0.0 and rows["seed 1"]["drift_worst"] > 0
    assert rows[bench.TRUTH_ROW]["drift_first"] == pytest.approx(50.0)
    # the spread is the jitter's alone: the ground-truth start (far larger here) is left out
    worst = [r["drift_worst"] for k, r in rows.items() if k != bench.TRUTH_ROW]
    assert rows[bench.TRUTH_ROW]["drift_worst"] > 10 * max(worst)
    assert sens["captures"]["toy"]["drift_worst_spread"] == pytest.approx(max(worst) - min(worst))
    assert rows["seed 2"]["iou_min"] == pytest.approx(0.968)       # frame 0 left out
    # the report shows the section with its spread
    res = _results()
    res["sensitivity"] = {**sens, "command": "./emc bench", "run": bench._run_info(1.0)}
    text = bench.build_report(res)
    assert "## Sensitivity to the frame-0 mesh" in text and "standard deviation 0.001 world units" in text
    assert f"toy: worst-frame drift spread (largest minus smallest of the rows above, " \
           f"*{bench.TRUTH_ROW}* left out) {bench._pct(max(worst) - min(worst))}" in text
    assert (f"from a frame-0 mesh on the ground truth the worst frame drifts "
            f"{bench._pct(rows[bench.TRUTH_ROW]['drift_worst'])}") in text


def test_issue3_section_is_not_rewritten_without_the_sample(tmp_path, capsys):
    # --captures none with the issue-3 section on used to rewrite it without the sample's
    # frame-0 figures; now it stops before running anything and names the way out
    out = tmp_path / "bench"
    with pytest.raises(SystemExit) as e:
        bench.main(["--captures", "none", "--skip-speed", "--out-dir", str(out),
                    "--report", str(tmp_path / "B.md")])
    assert e.value.code == 2
    assert "--skip-issue3" in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "B.md").exists()
