"""scripts/submission_size.py (how much of the stop's size limits a session has used) and scripts/keep_loop.sh
(commits the runs in training only while they fit): sessions 21-22 lost every commit to a submission over 256 MiB
of diffs."""

import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MIB = 1 << 20
GIT_ENV = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t"}


@pytest.fixture
def repo(tmp_path):
    repo = tmp_path / "repo"
    (repo / "scripts").mkdir(parents=True)
    for f in ("submission_size.py", "keep_loop.sh", "keep_inflight.sh"):
        shutil.copy(os.path.join(ROOT, "scripts", f), repo / "scripts" / f)
    (repo / ".gitignore").write_text("/runs/\n/logs/\n")
    git(repo, "init", "-q")
    git(repo, "add", ".")
    git(repo, "commit", "-qm", "base")
    (repo / "logs").mkdir()
    (repo / "logs" / "landed-base").write_text(git(repo, "rev-parse", "HEAD"))
    return repo


def git(repo, *args):
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True, text=True,
                          env=GIT_ENV).stdout


def size(repo, *args):
    return subprocess.run([sys.executable, str(repo / "scripts" / "submission_size.py"), *args], cwd=repo,
                          capture_output=True, text=True, env=GIT_ENV)


def test_binary_changes_count_old_and_new_blob_and_text_its_patch(repo):
    (repo / "ck.bin").write_bytes(os.urandom(2 * MIB))
    (repo / "notes.txt").write_text("".join(f"line {i}\n" for i in range(100)))
    git(repo, "add", ".")
    git(repo, "commit", "-qm", "add")
    (repo / "ck.bin").write_bytes(os.urandom(MIB + MIB // 2))  # replaced: 2 MiB out, 1.5 MiB in
    git(repo, "commit", "-qam", "replace")
    patch = len(git(repo, "log", "-p", "--no-color", "--format=", "HEAD~2..HEAD").encode())
    assert patch < 10_000  # the binary changes are one line each in the patch; the text file is the rest
    expected = 2 * MIB + 2 * MIB + 1.5 * MIB + patch  # added 2, then 2 + 1.5 for the replacement
    out = size(repo)
    assert out.returncode == 0 and "2 commit(s)" in out.stdout, out.stdout + out.stderr
    assert f"diffs {expected / MIB:.1f} MiB" in out.stdout, out.stdout
    assert size(repo, "--max-diff-mib", str((expected - 50_000) / MIB)).returncode == 1
    assert size(repo, "--max-diff-mib", str((expected + 50_000) / MIB)).returncode == 0
    # random bytes pack to about themselves: both versions of the checkpoint are sent
    packed = float(out.stdout.split("packed ")[1].split(" MiB")[0])
    assert 3.4 <= packed <= 3.7, out.stdout
    # the working tree's changes under a path, as if committed now: the file in HEAD plus the file on disk
    (repo / "ck.bin").write_bytes(os.urandom(MIB))
    out = size(repo, "--with", "ck.bin")
    assert f"with ck.bin: packed {(packed * MIB + MIB) / MIB:.1f}" in out.stdout
    assert f"diffs {(expected + 2.5 * MIB) / MIB:.1f} MiB" in out.stdout.split("with ck.bin")[1], out.stdout


def test_submission_size_refuses_an_unknown_base_in_one_line(repo):
    out = size(repo, "--base", "no-such-rev")
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "no-such-rev" in out.stderr
    (repo / "logs" / "landed-base").unlink()
    out = size(repo)
    assert out.returncode == 2 and "logs/landed-base" in out.stderr


def keep(repo, **env):
    return subprocess.run(["bash", str(repo / "scripts" / "keep_loop.sh")], cwd=repo, capture_output=True, text=True,
                          env={**GIT_ENV, "KEEP_ONCE": "1", **env}, timeout=120)


def test_keep_loop_commits_the_runs_in_training_only_within_its_budget(repo):
    run = repo / "runs" / "v2" / "point-robot" / "tcmrl-full" / "seed0"
    run.mkdir(parents=True)
    (run / "checkpoint.pt").write_bytes(os.urandom(MIB))
    (run / "config.json").write_text('{"steps": 10}')
    (repo / "work.txt").write_text("someone's staged work\n")
    git(repo, "add", "work.txt")
    out = keep(repo, KEEP_BUDGET_MIB="10")
    assert out.returncode == 0 and "committed evidence/inflight" in out.stdout, out.stdout + out.stderr
    kept = "evidence/inflight/v2/point-robot/tcmrl-full/seed0"
    assert set(git(repo, "show", "--name-only", "--format=", "HEAD").split()) == {f"{kept}/checkpoint.pt",
                                                                                  f"{kept}/config.json"}
    assert git(repo, "diff", "--cached", "--name-only").split() == ["work.txt"]  # still staged, not committed
    out = keep(repo, KEEP_BUDGET_MIB="10")
    assert "nothing new" in out.stdout and git(repo, "rev-list", "--count", "HEAD") == "2\n"
    # the checkpoint moves on: committing it again would pass a budget of 2 MiB (1 committed + 1 out + 1 in)
    (run / "checkpoint.pt").write_bytes(os.urandom(MIB))
    out = keep(repo, KEEP_BUDGET_MIB="2")
    assert "not committed" in out.stdout and git(repo, "rev-list", "--count", "HEAD") == "2\n", out.stdout
    assert (repo / kept / "checkpoint.pt").read_bytes() == (run / "checkpoint.pt").read_bytes()  # copied all the same


@pytest.mark.parametrize("env, word", [({"KEEP_EVERY": "0"}, "KEEP_EVERY"), ({"KEEP_EVERY": "1.5"}, "KEEP_EVERY"),
                                       ({"KEEP_BUDGET_MIB": "lots"}, "KEEP_BUDGET_MIB")])
def test_keep_loop_refuses_bad_settings_in_one_line(repo, env, word):
    out = keep(repo, **env)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and word in out.stderr
