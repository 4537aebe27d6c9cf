"""--overwrite and every other delete-and-replace touch only a folder the project wrote (issue
45): evla_jax/atomic.py's check_replace (before any work) and swap_in (the one folder swap),
as the dataset writer, the imported-checkpoint writer and the Hugging Face export use them.
Each test plants a user's files where the output goes and checks every one survives; the policy
export's own cases are in test_export_guards.py."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from evla_jax import atomic

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def files_under(folder) -> list[str]:
    return sorted(os.path.relpath(os.path.join(d, f), folder) for d, _, fs in os.walk(folder) for f in fs)


def plant_user_files(path) -> dict:
    os.makedirs(os.path.join(path, "sub"), exist_ok=True)
    content = {"thesis.tex": "years of work", "sub/data.csv": "1,2,3"}
    for rel, text in content.items():
        with open(os.path.join(path, rel), "w") as f:
            f.write(text)
    return content


def survived(path, content) -> bool:
    return all(open(os.path.join(path, rel)).read() == text for rel, text in content.items())


def test_check_replace_and_swap_in(tmp_path):
    final = str(tmp_path / "out")
    atomic.check_replace(final, False)  # absent: fine either way
    os.makedirs(final)
    with pytest.raises(FileExistsError, match="exists already: pass --overwrite"):
        atomic.check_replace(final, False)
    atomic.check_replace(final, True)  # an empty folder: nothing to lose
    mine = plant_user_files(final)
    with pytest.raises(FileExistsError, match="not a folder that evla_jax wrote .*nothing was deleted"):
        atomic.check_replace(final, True)
    tmp = atomic.tmp_sibling(final)
    os.makedirs(tmp)
    open(os.path.join(tmp, "new.txt"), "w").write("new")
    with pytest.raises(FileExistsError):  # swap_in checks again: the folder may have appeared meanwhile
        atomic.swap_in(tmp, final, atomic.has_marker)
    assert survived(final, mine) and os.path.isdir(tmp)
    # a folder this project marked is replaced whole, with nothing of the old one left
    ours = str(tmp_path / "ours")
    os.makedirs(ours)
    atomic.write_marker(ours, "test")
    open(os.path.join(ours, "old.txt"), "w").write("old")
    atomic.check_replace(ours, True)
    atomic.write_marker(tmp, "test")
    atomic.swap_in(tmp, ours, atomic.has_marker)
    assert sorted(os.listdir(ours)) == [atomic.MARKER, "new.txt"] and not os.path.exists(tmp)
    assert sorted(os.listdir(tmp_path)) == ["ours", "out"]  # no .old or temporary folder left
    link = tmp_path / "link"
    link.symlink_to(final)
    with pytest.raises(FileExistsError, match="is a file or a link"):
        atomic.check_replace(str(link), True)


def test_the_dataset_writer_overwrites_only_its_own_datasets(tmp_path):
    from evla_jax.data.testing import make_fake_libero

    version = tmp_path / "data" / "evla_sim_real" / "1.0.0"
    mine = plant_user_files(str(version))  # a user's folder where the dataset would go
    with pytest.raises(FileExistsError, match="not a dataset that evla_jax wrote"):
        make_fake_libero(str(tmp_path / "data"), "evla_sim_real", episodes=1, steps=3, image_size=8,
                         wrist=False, overwrite=True)
    assert survived(str(version), mine)
    assert sorted(os.listdir(tmp_path / "data")) == ["evla_sim_real"]  # no temporary folder left
    # a dataset it wrote is replaced (the marker says so), whole
    make_fake_libero(str(tmp_path / "data"), "other", episodes=1, steps=3, image_size=8, wrist=False)
    first = files_under(str(tmp_path / "data" / "other"))
    assert any(f.endswith(atomic.MARKER) for f in first)
    make_fake_libero(str(tmp_path / "data"), "other", episodes=2, steps=3, image_size=8, wrist=False,
                     overwrite=True)
    from evla_jax.data.write import is_written_here

    assert is_written_here(str(tmp_path / "data" / "other" / "1.0.0"))


def test_the_imported_checkpoint_writer_refuses_a_users_folder(tmp_path):
    from evla_jax.models.config import get_model_config
    from evla_jax.weights.checkpoint import ImportedCheckpointError, save_imported

    out = str(tmp_path / "ckpt")
    mine = plant_user_files(out)
    with pytest.raises(ImportedCheckpointError, match="not an imported checkpoint that evla_jax wrote"):
        save_imported(out, {("w",): np.zeros(2, np.float32)}, get_model_config("debug"), overwrite=True)
    assert survived(out, mine) and sorted(os.listdir(tmp_path)) == ["ckpt"]


def test_the_hf_export_cli_refuses_a_users_folder_before_reading(tmp_path):
    out = str(tmp_path / "hf")
    mine = plant_user_files(out)
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    env.pop("EVLA_DEBUG", None)
    p = subprocess.run([sys.executable, "-m", "evla_jax.weights.export_hf", f"--run={tmp_path}/no_run",
                        f"--out={out}", "--overwrite"], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 1, p.stderr[-2000:]
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr[-2000:]
    assert out in lines[0] and "nothing was deleted" in lines[0]
    assert survived(out, mine) and sorted(os.listdir(tmp_path)) == ["hf"]
