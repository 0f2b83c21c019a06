import subprocess

import numpy as np

from ppt.versions import git_commit, versions


def test_a_snapshot_names_its_commit_whatever_git_surrounds_it(tmp_path):
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)  # a repository around it, with no commits
    (tmp_path / "SOURCE_COMMIT").write_text("0123abcd\n")
    assert git_commit(tmp_path) == "0123abcd"


def test_a_checkout_reports_its_head_and_whether_it_is_dirty(tmp_path):
    run = lambda *a: subprocess.run(["git", "-C", str(tmp_path), *a], check=True, capture_output=True, text=True)
    run("init", "-q")
    (tmp_path / "f").write_text("x")
    run("add", "f")
    run("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    head = run("rev-parse", "HEAD").stdout.strip()
    assert git_commit(tmp_path) == head
    (tmp_path / "f").write_text("y")
    assert git_commit(tmp_path) == head + "+dirty"
    assert git_commit(tmp_path / "missing") is None
    assert {"python", "commit", "jax", "mujoco"} <= set(versions())


def test_extra_packages_are_recorded_and_a_missing_one_is_none():
    out = versions(("numpy", "no-such-package-ppt"))
    assert out["numpy"] == np.__version__ and out["no-such-package-ppt"] is None
    assert out["jax"] is not None  # the project's own packages stay
