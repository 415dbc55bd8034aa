"""Sweep archives (workflows/sweeps/archive.py): a round trip rebuilds the same report under another root,
the bytes are reproducible, restores keep finished runs and refuse conflicts, corrupt archives fail clearly."""

import io
import json
import os
import tarfile

import pytest

from navimaster_jax.workflows.sweeps import build_report
from navimaster_jax.workflows.sweeps.archive import ArchiveError, archive, archive_after, archive_all, restore
from navimaster_jax.workflows.sweeps.runs import RunSpec


def _write(path, obj):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(obj if isinstance(obj, str) else json.dumps(obj))


def _record(key, grounded):
    return {
        "key": key,
        "task": "gui",
        "reward": 1.0 + grounded,
        "grounding": float(grounded),
        "located": True,
        "type": 1.0,
    }


def _fake_root(root):
    keys = [{"task": "gui", "i": i} for i in range(4)]
    _write(
        os.path.join(root, "_prep", "fp1", "eval", "heldout_before.json"),
        {"records": [_record(k, False) for k in keys]},
    )
    _write(os.path.join(root, "_prep", "fp1", "standin", "model.bin"), "weights the report never reads")
    _write(
        os.path.join(root, "reward_mode", "sweep.json"),
        {
            "variants": [
                {"name": "dense", "overrides": {"reward.variant": "dense"}},
                {"name": "sparse", "overrides": {"reward.variant": "sparse"}},
            ]
        },
    )
    for k in range(3):
        for variant, shift in (("dense", 0.0), ("sparse", -0.05)):
            wd = os.path.join(root, "reward_mode", variant, f"seed_{k}")
            held = {"mean_reward": 0.6 + 0.01 * k + shift, "grounding_success_rate": 0.3 + 0.02 * k, "n": 4}
            _write(
                os.path.join(wd, "results.json"),
                {"variant": variant, "seed": k, "overrides": {"reward.variant": variant}, "heldout": held},
            )
            _write(
                os.path.join(wd, "metrics.jsonl"),
                "".join(json.dumps({"step": s, "reward/total": 0.1 * s}) + "\n" for s in (1, 2)),
            )
            _write(
                os.path.join(wd, "eval", "heldout.json"),
                {"records": [_record(kk, i < k) for i, kk in enumerate(keys)]},
            )
            _write(os.path.join(wd, "checkpoints", "10", "state"), "a checkpoint")
    # seed_3 of dense is unfinished (no results.json): not archived
    _write(os.path.join(root, "reward_mode", "dense", "seed_3", "checkpoints", "5", "state"), "partial")
    # a twin reuse in another family, pointing at reward_mode/dense/seed_0 by an absolute path
    twin = os.path.join(os.path.abspath(root), "reward_mode", "dense", "seed_0")
    wd = os.path.join(root, "theta_h", "theta_h_1", "seed_0")
    res = {
        "variant": "theta_h_1",
        "seed": 0,
        "overrides": {},
        "heldout": {"mean_reward": 0.6},
        "reused_from": twin,
    }
    _write(os.path.join(wd, "results.json"), res)
    _write(os.path.join(wd, "metrics.jsonl"), json.dumps({"step": 1, "reward/total": 0.1}) + "\n")


def test_a_round_trip_rebuilds_the_same_report_under_another_root(tmp_path):
    src, dst = str(tmp_path / "src"), str(tmp_path / "dst")
    _fake_root(src)
    manifests = archive_all(src, str(tmp_path / "arch"))
    assert [m["sweep"] for m in manifests] == ["reward_mode", "theta_h"]
    assert manifests[0]["runs"] == [f"{v}/seed_{k}" for v in ("dense", "sparse") for k in range(3)]
    for m in manifests:
        r = restore(str(tmp_path / "arch" / f"{m['sweep']}.tar.gz"), dst)
        assert r["restored"] == m["runs"] and r["kept"] == []
    assert not os.path.exists(os.path.join(dst, "reward_mode", "dense", "seed_3"))
    assert not os.path.exists(os.path.join(dst, "reward_mode", "dense", "seed_0", "checkpoints"))
    assert not os.path.exists(os.path.join(dst, "_prep", "fp1", "standin"))
    for rel in (
        "reward_mode/sparse/seed_2/eval/heldout.json",
        "reward_mode/dense/seed_1/metrics.jsonl",
        "_prep/fp1/eval/heldout_before.json",
        "reward_mode/sweep.json",
    ):
        assert open(os.path.join(dst, rel)).read() == open(os.path.join(src, rel)).read()
    reused = json.load(open(os.path.join(dst, "theta_h", "theta_h_1", "seed_0", "results.json")))
    assert reused["reused_from"] == os.path.join(os.path.abspath(dst), "reward_mode", "dense", "seed_0")
    a = build_report(src, str(tmp_path / "rep_src"), ["heldout/mean_reward"])
    b = build_report(dst, str(tmp_path / "rep_dst"), ["heldout/mean_reward"])
    assert a["claims"] and json.dumps(a["claims"]) == json.dumps(b["claims"])  # NaN-safe
    assert open(a["claims_md"]).read() == open(b["claims_md"]).read()
    assert open(a["sweeps"]["reward_mode"]["csv"]).read() == open(b["sweeps"]["reward_mode"]["csv"]).read()


def test_archiving_the_same_runs_twice_gives_the_same_bytes(tmp_path):
    src = str(tmp_path / "src")
    _fake_root(src)
    archive(src, "reward_mode", str(tmp_path / "a.tar.gz"))
    os.utime(os.path.join(src, "reward_mode", "dense", "seed_0", "results.json"), (1, 1))
    archive(src, "reward_mode", str(tmp_path / "b.tar.gz"))
    assert (tmp_path / "a.tar.gz").read_bytes() == (tmp_path / "b.tar.gz").read_bytes()


def test_a_restore_keeps_identical_finished_runs_and_refuses_different_ones(tmp_path):
    src, dst = str(tmp_path / "src"), str(tmp_path / "dst")
    _fake_root(src)
    path = str(tmp_path / "rm.tar.gz")
    archive(src, "reward_mode", path)
    restore(path, dst)
    again = restore(path, dst)
    assert again["restored"] == [] and len(again["kept"]) == 6
    bad = os.path.join(dst, "reward_mode", "sparse", "seed_1", "results.json")
    _write(bad, {"variant": "sparse", "seed": 1, "heldout": {"mean_reward": 0.0}})
    os.remove(os.path.join(dst, "reward_mode", "dense", "seed_2", "results.json"))
    with pytest.raises(ArchiveError, match=r"differ from the archive's: sparse/seed_1"):
        restore(path, dst)
    assert not os.path.exists(os.path.join(dst, "reward_mode", "dense", "seed_2", "results.json"))


def _tar(path, members):
    with tarfile.open(path, "w:gz") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))


def test_corrupt_or_foreign_archives_fail_with_the_file_named(tmp_path):
    src = str(tmp_path / "src")
    _fake_root(src)
    good = tmp_path / "good.tar.gz"
    archive(src, "reward_mode", str(good))
    cut = tmp_path / "cut.tar.gz"
    cut.write_bytes(good.read_bytes()[:200])
    with pytest.raises(ArchiveError, match=r"cut\.tar\.gz: not a readable sweep archive"):
        restore(str(cut), str(tmp_path / "dst"))
    _tar(str(tmp_path / "plain.tar.gz"), {"x/results.json": b"{}"})
    with pytest.raises(ArchiveError, match=r"plain\.tar\.gz: no ARCHIVE\.json"):
        restore(str(tmp_path / "plain.tar.gz"), str(tmp_path / "dst"))
    manifest = json.dumps({"sweep": "s", "runs": ["v/seed_0"]}).encode()
    _tar(str(tmp_path / "up.tar.gz"), {"ARCHIVE.json": manifest, "s/../../etc/x": b"x"})
    with pytest.raises(ArchiveError, match=r"member 's/\.\./\.\./etc/x' is not a plain relative file"):
        restore(str(tmp_path / "up.tar.gz"), str(tmp_path / "dst"))
    _tar(str(tmp_path / "short.tar.gz"), {"ARCHIVE.json": manifest})
    with pytest.raises(
        ArchiveError, match=r"run 'v/seed_0' is listed in ARCHIVE\.json but its results\.json"
    ):
        restore(str(tmp_path / "short.tar.gz"), str(tmp_path / "dst"))
    _tar(str(tmp_path / "bad.tar.gz"), {"ARCHIVE.json": b"{not json"})
    with pytest.raises(ArchiveError, match=r"ARCHIVE\.json is corrupt"):
        restore(str(tmp_path / "bad.tar.gz"), str(tmp_path / "dst"))
    with pytest.raises(ArchiveError, match=r"no family 'theta_d' under"):
        archive(src, "theta_d", str(tmp_path / "x.tar.gz"))
    with pytest.raises(ArchiveError, match=r"sweep root not found"):
        archive_all(str(tmp_path / "nowhere"), str(tmp_path / "arch"))


def test_archive_after_rewrites_the_family_archive_after_each_finished_run(tmp_path):
    src = str(tmp_path / "src")
    _fake_root(src)
    lines = []
    on_done = archive_after(src, "reward_mode", str(tmp_path / "arch"), log=lines.append)
    run = RunSpec(
        "c.py", "reward_mode", "dense", 1, {}, {}, os.path.join(src, "reward_mode", "dense", "seed_1")
    )
    on_done(run)
    path = str(tmp_path / "arch" / "reward_mode.tar.gz")
    assert lines == [f"[sweep] dense/seed_1: archived (6 runs in {path})"]
    assert restore(path, str(tmp_path / "dst"))["restored"][-1] == "sparse/seed_2"
