"""Sweep archives (workflows/sweeps/archive.py): a round trip rebuilds the same report under another root,
the bytes are reproducible and unchanged runs are not rewritten, restores keep finished runs and refuse
conflicts, corrupt archives fail clearly."""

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
    src, dst, arch = str(tmp_path / "src"), str(tmp_path / "dst"), str(tmp_path / "arch")
    _fake_root(src)
    manifests = archive_all(src, arch)
    assert [m["sweep"] for m in manifests] == ["reward_mode", "theta_h"]
    assert manifests[0]["runs"] == [f"{v}/seed_{k}" for v in ("dense", "sparse") for k in range(3)]
    assert os.path.isfile(os.path.join(arch, "reward_mode", "dense", "seed_2.tar.gz"))
    assert os.path.isfile(os.path.join(arch, "_prep", "fp1.tar.gz"))
    r = restore(arch, dst)
    assert len(r["restored"]) == 7 and r["kept"] == [] and "theta_h/theta_h_1/seed_0" in r["restored"]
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


def test_the_same_runs_give_the_same_bytes_and_only_new_runs_are_written(tmp_path):
    src, arch = str(tmp_path / "src"), str(tmp_path / "arch")
    _fake_root(src)
    os.remove(os.path.join(src, "reward_mode", "sparse", "seed_2", "results.json"))  # not finished yet
    first = archive(src, "reward_mode", arch)
    assert len(first["written"]) == 7  # sweep.json, 5 runs, the preparation
    path = os.path.join(arch, "reward_mode", "dense", "seed_0.tar.gz")
    before = open(path, "rb").read()
    os.utime(os.path.join(src, "reward_mode", "dense", "seed_0", "results.json"), (1, 1))
    _write(
        os.path.join(src, "reward_mode", "sparse", "seed_2", "results.json"), {"variant": "sparse", "seed": 2}
    )
    again = archive(src, "reward_mode", arch)
    assert again["written"] == [os.path.join("reward_mode", "sparse", "seed_2.tar.gz")]
    assert open(path, "rb").read() == before


def test_a_restore_keeps_identical_finished_runs_and_refuses_different_ones(tmp_path):
    src, dst, arch = str(tmp_path / "src"), str(tmp_path / "dst"), str(tmp_path / "arch")
    _fake_root(src)
    archive(src, "reward_mode", arch)
    restore(arch, dst)
    again = restore(arch, dst)
    assert again["restored"] == [] and len(again["kept"]) == 6
    bad = os.path.join(dst, "reward_mode", "sparse", "seed_1", "results.json")
    _write(bad, {"variant": "sparse", "seed": 1, "heldout": {"mean_reward": 0.0}})
    os.remove(os.path.join(dst, "reward_mode", "dense", "seed_2", "results.json"))
    with pytest.raises(ArchiveError, match=r"differ from the archive's: reward_mode/sparse/seed_1"):
        restore(arch, dst)
    assert not os.path.exists(os.path.join(dst, "reward_mode", "dense", "seed_2", "results.json"))


def _tar(path, members):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with tarfile.open(path, "w:gz") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))


def test_corrupt_or_foreign_archives_fail_with_the_file_named(tmp_path):
    src = str(tmp_path / "src")
    _fake_root(src)
    good = tmp_path / "good"
    archive(src, "reward_mode", str(good))
    run = good / "reward_mode" / "dense" / "seed_0.tar.gz"
    run.write_bytes(run.read_bytes()[:100])
    with pytest.raises(ArchiveError, match=r"seed_0\.tar\.gz: not a readable sweep archive"):
        restore(str(good), str(tmp_path / "dst"))
    cases = {
        "up": ({"../../etc/x": b"x"}, r"member '\.\./\.\./etc/x' is not a plain relative file"),
        "short": ({"metrics.jsonl": b""}, r"seed_0\.tar\.gz: no results\.json"),
        "bad": ({"results.json": b"{not json"}, r"results\.json is corrupt"),
    }
    for name, (members, message) in cases.items():
        _tar(str(tmp_path / name / "fam" / "v" / "seed_0.tar.gz"), members)
        with pytest.raises(ArchiveError, match=message):
            restore(str(tmp_path / name), str(tmp_path / "dst"))
    os.makedirs(tmp_path / "empty" / "fam")
    with pytest.raises(ArchiveError, match=r"no archived run"):
        restore(str(tmp_path / "empty"), str(tmp_path / "dst"))
    with pytest.raises(ArchiveError, match=r"archive directory not found"):
        restore(str(tmp_path / "nowhere"), str(tmp_path / "dst"))
    with pytest.raises(ArchiveError, match=r"no family 'theta_d' under"):
        archive(src, "theta_d", str(tmp_path / "x"))
    with pytest.raises(ArchiveError, match=r"sweep root not found"):
        archive_all(str(tmp_path / "nowhere"), str(tmp_path / "arch"))


def test_archive_after_archives_the_family_after_each_finished_run(tmp_path):
    src, arch = str(tmp_path / "src"), str(tmp_path / "arch")
    _fake_root(src)
    lines = []
    on_done = archive_after(src, "reward_mode", arch, log=lines.append)
    run = RunSpec(
        "c.py", "reward_mode", "dense", 1, {}, {}, os.path.join(src, "reward_mode", "dense", "seed_1")
    )
    on_done(run)
    assert lines == [f"[sweep] dense/seed_1: archived in {arch} (6 runs of reward_mode)"]
    assert len(restore(arch, str(tmp_path / "dst"))["restored"]) == 6
