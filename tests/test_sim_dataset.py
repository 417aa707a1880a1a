"""`arborseg sim generate|stats|bench`: determinism, resumability, errors (real CLI, real renderer)."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import PY, ROOT, arborseg
from tests.sim_helpers import require_egl

# measures no time and binds no fixed port: `make test` runs it beside another module (pytest-xdist)
pytestmark = pytest.mark.parallel

# the two presets that build fastest: these tests are about the frames and files, not the trees
GEN = ["sim", "generate", "--species", "ca_black_oak,eastern_cottonwood", "--instances", "1", "--size", "64x53",
       "--quiet"]
FRAMES = 4
# the GEN runs several tests read: two workers, one worker, two workers on another seed
SETTINGS = {"a": ["--workers", "2"], "b": ["--workers", "1"], "c": ["--workers", "2", "--seed", "1"]}


def tree_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != ".lock"}


@pytest.fixture(scope="module")
def egl():
    require_egl()


@pytest.fixture(scope="module")
def generated(egl, tmp_path_factory):
    """The folder of GEN with FRAMES frames a tree and SETTINGS[key], rendered once for the module."""
    done = {}

    def get(key):
        if key not in done:
            out = tmp_path_factory.mktemp(f"gen-{key}")
            arborseg(*GEN, "--frames", str(FRAMES), "--out", out, *SETTINGS[key], check=True, timeout=300)
            done[key] = out
        return done[key]

    return get


@pytest.mark.slow
def test_same_seed_same_bytes_whatever_the_workers(generated):
    fa, fb, fc = (tree_files(generated(k)) for k in "abc")
    assert len([k for k in fa if k.endswith(".png")]) == 2 * FRAMES * 3  # rgb, depth, labels per frame
    assert fa.keys() == fb.keys()
    for k in fa:
        assert fa[k] == fb[k], f"{k} differs between two runs with the same seed"
    assert fa["ca_black_oak_00/rgb/000002.png"] != fc["ca_black_oak_00/rgb/000002.png"]
    meta = json.loads(fa["ca_black_oak_00/meta.json"])
    assert meta["species"] == "ca_black_oak" and meta["instance"] == 0 and meta["seed"] == 0
    assert {"sun_elevation_deg", "sun_azimuth_deg"} <= set(meta["sun"]) and "axial" in meta["noise_defaults"]
    assert meta["intrinsics"]["width"] == 64 and meta["intrinsics"]["fx"] == pytest.approx(365.5 / 8)


@pytest.mark.slow
def test_sampled_trees_same_bytes_and_their_draws_in_meta(egl, tmp_path):
    # a pool of two light presets keeps the tree builds short
    gen = ["sim", "generate", "--species", "sampled", "--pool", "quaking_aspen,eastern_cottonwood", "--instances", "2",
           "--frames", "2", "--size", "64x53", "--quiet"]
    arborseg(*gen, "--out", tmp_path / "a", "--workers", "2", check=True, timeout=300)
    arborseg(*gen, "--out", tmp_path / "b", "--workers", "1", check=True, timeout=300)
    fa, fb = tree_files(tmp_path / "a"), tree_files(tmp_path / "b")
    assert fa.keys() == fb.keys() and len([k for k in fa if k.endswith(".png")]) == 2 * 2 * 3
    assert all(fa[k] == fb[k] for k in fa), "two runs of the same sampled set differ"
    meta = json.loads(fa["sampled_01/meta.json"])
    assert meta["species"] == "sampled" and meta["instance"] == 1
    assert meta["sampling"]["pool"] == ["eastern_cottonwood", "quaking_aspen"]
    assert meta["sampling"]["species"]["levels"] in (3, 4) and meta["sun"]["sun_color"] == meta["sampling"]["look"]["sun_color"]
    assert fa["sampled_00/rgb/000001.png"] != fa["sampled_01/rgb/000001.png"]


@pytest.mark.slow
def test_recording_carries_ground_truth_and_geometry(generated):
    import numpy as np

    from edge.recording import RecordingReader

    r = RecordingReader(generated("b") / "eastern_cottonwood_00")
    assert len(r) == FRAMES
    for rec in r:
        f = rec.frame
        assert f.gt_labels is not None and set(np.unique(f.gt_labels)) <= {0, 1, 2, 3, 4, 5}
        np.testing.assert_allclose(f.gravity, [0, 1, 0], atol=1e-9)
        assert f.camera_height == pytest.approx(f.pose[2, 3])
        # sky has no depth; everything else does (within the 65 m of the 16-bit format)
        sky = f.gt_labels == 1
        assert np.isnan(f.depth[sky]).all()
        assert np.isfinite(f.depth[(f.gt_labels >= 2)]).all()
        assert 1.0 <= rec.entry["distance_m"] <= 8.0


def _count_frames(root: Path) -> int:
    return sum(len(p.read_bytes().splitlines()) for p in root.glob("*/frames.jsonl"))


def _start_generate(out: Path, frames: int, workers: int, until_frames: int) -> subprocess.Popen:
    """A `sim generate` run of GEN in a session of its own, once it has written ``until_frames``."""
    cmd = [PY, "-m", "edge.cli.main", *GEN, "--frames", str(frames), "--out", str(out), "--workers", str(workers)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 240
    while _count_frames(out) < until_frames and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    if proc.poll() is not None:
        pytest.fail("the run ended before it could be killed")
    return proc


@pytest.mark.slow
def test_kill_mid_run_then_rerun_gives_the_complete_set(egl, tmp_path):
    frames = 30
    killed = tmp_path / "killed"
    proc = _start_generate(killed, frames, workers=2, until_frames=8)
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # the whole run: main process and workers
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    partial = _count_frames(killed)
    assert 8 <= partial < 2 * frames
    p = arborseg(*GEN, "--frames", str(frames), "--out", killed, "--workers", "2", check=True, timeout=300)
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["frames_skipped"] >= 8 and summary["frames_rendered"] == 2 * frames - summary["frames_skipped"]
    for tree in ("ca_black_oak_00", "eastern_cottonwood_00"):
        seqs = [json.loads(l)["seq"] for l in (killed / tree / "frames.jsonl").read_text().splitlines()]
        assert seqs == list(range(frames)), f"{tree}: frames missing or duplicated"
        assert len(list((killed / tree / "rgb").glob("*.png"))) == frames
        assert not list((killed / tree).rglob("*.tmp"))
    # and it is the same data a run that was never interrupted writes
    clean = tmp_path / "clean"
    arborseg(*GEN, "--frames", str(frames), "--out", clean, "--workers", "2", check=True, timeout=300)
    fk, fc = tree_files(killed), tree_files(clean)
    assert fk.keys() == fc.keys()
    assert all(fk[k] == fc[k] for k in fk)
    # a third run has nothing left to do
    p = arborseg(*GEN, "--frames", str(frames), "--out", killed, "--workers", "2", check=True, timeout=300)
    assert json.loads(p.stdout.strip().splitlines()[-1])["frames_rendered"] == 0


@pytest.mark.slow
def test_stats_reports_class_shares_and_species_split(generated):
    root = generated("a")
    p = arborseg("sim", "stats", root, "--json", check=True)
    s = json.loads(p.stdout)
    assert s["recordings"] == 2 and s["frames"] == 2 * FRAMES
    assert sum(s["class_percent"].values()) == pytest.approx(100, abs=0.01)
    assert set(s["species"]) == {"ca_black_oak", "eastern_cottonwood"}
    assert s["species"]["eastern_cottonwood"]["frame_share_percent"] == pytest.approx(50)
    assert s["paper_table_i"]["leaf"] == 22.6
    text = arborseg("sim", "stats", root, check=True).stdout
    assert "paper Table I" in text and "eastern_cottonwood" in text


@pytest.mark.slow
def test_unknown_species_lists_available_in_the_cli(tmp_path):
    p = arborseg("sim", "generate", "--species", "baobab", "--out", tmp_path)
    assert p.returncode == 2
    assert "unknown species 'baobab'" in p.stderr and "weeping_willow" in p.stderr and "quaking_aspen" in p.stderr


@pytest.mark.slow
def test_bad_species_file_names_key_in_the_cli(tmp_path):
    from sim_sources import species as species_mod

    bad = tmp_path / "odd.toml"
    bad.write_text((species_mod._bundled_dir() / "sassafras.toml").read_text().replace("leaf_scale = 0.25", "leaf_scale = -1.0"))
    p = arborseg("sim", "generate", "--species", bad, "--out", tmp_path / "o")
    assert p.returncode == 2 and "odd.toml" in p.stderr and "'leaf_scale'" in p.stderr


@pytest.mark.slow
def test_bench_prints_one_json_object(egl):
    p = arborseg("sim", "bench", "--json", "--frames", "3", "--size", "64x53", "--species", "ca_black_oak",
                 check=True, timeout=300)
    r = json.loads(p.stdout)
    assert r["name"] == "sim" and r["n"] == 3 and r["size"] == "64x53"
    assert r["median_ms"] > 0 and r["fps"] == pytest.approx(1000 / r["median_ms"])
    assert r["median_ms"] >= r["render_median_ms"] and r["bytes_per_frame"] > 0
    assert set(r["per_species"]) == {"ca_black_oak"} and r["per_species"]["ca_black_oak"]["triangles"] > 1000


def test_sim_help_does_not_import_gl():
    code = ("import sys; from edge.cli.main import main\n"
            "try:\n    main(['sim', 'generate', '--help'])\nexcept SystemExit:\n    pass\n"
            "bad = [m for m in ('moderngl', 'glcontext', 'torch', 'sim_sources.render') if m in sys.modules]\n"
            "print('LOADED', bad)")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert "LOADED []" in p.stdout, p.stdout + p.stderr


@pytest.mark.slow
def test_bench_module_speaks_the_edge_bench_protocol(egl):
    import argparse

    from sim_sources import bench

    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    r = bench.run(p.parse_args(["--frames", "2", "--size", "64x53", "--species", "ca_black_oak"]))
    assert r["name"] == "sim" and r["n"] == 2 and set(r["per_species"]) == {"ca_black_oak"}
    assert {"median_ms", "p99_ms", "fps"} <= set(r)


@pytest.mark.slow
def test_a_killed_run_leaves_no_worker_behind(egl, tmp_path):
    """SIGKILL of the run alone (not its process group, as a supervisor or the OOM killer does): its
    worker must not stay behind, rendering or waiting on the pool's queue."""
    out = tmp_path / "killed"
    proc = _start_generate(out, 400, workers=1, until_frames=2)
    try:
        proc.kill()
        proc.wait(timeout=30)
        deadline = time.monotonic() + 20
        alive = True
        while alive and time.monotonic() < deadline:
            try:
                os.killpg(proc.pid, 0)  # the run's session: its worker, if one is left
                time.sleep(0.1)
            except ProcessLookupError:
                alive = False
        assert not alive, "a worker outlived the killed run"
        frames = _count_frames(out)
        time.sleep(1.0)
        assert _count_frames(out) == frames < 800
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
