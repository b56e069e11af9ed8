"""The kneenav command: register, demo, and how user mistakes are reported."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from kneenav import RegistrationResult
from kneenav import transforms as tf
from kneenav.cli import main
from kneenav.io import write_points


def _points(atlas_surface, distal_faces, tmp_path, shift=(1.0, 2.0, 1.0)):
    P = atlas_surface.sample(300, np.random.default_rng(0), distal_faces)
    path = tmp_path / "stylus.csv"
    write_points(path, P + np.asarray(shift))
    return P, path


def test_register_command(atlas_surface, distal_faces, tmp_path, femur_dir, capsys):
    P, path = _points(atlas_surface, distal_faces, tmp_path)
    out = tmp_path / "r.json"
    rc = main(["register", str(path), "--atlas", str(femur_dir / "LHDL_CT_femur_r.ply"),
               "--model", "rigid", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and "rigid" in text and "RMS mm" in text
    r = RegistrationResult.from_json(out)
    assert r.rms < 0.01
    np.testing.assert_allclose(r.transform[:3, 3], [-1, -2, -1], atol=0.05)


def test_register_with_init_file(atlas_surface, distal_faces, tmp_path, capsys):
    P, path = _points(atlas_surface, distal_faces, tmp_path, shift=(0, 0, 0))
    init = tf.perturbation(np.random.default_rng(2), P.mean(0), 10, 5)
    (tmp_path / "init.json").write_text(json.dumps(init.tolist()))
    rc = main(["register", str(path), "--init", str(tmp_path / "init.json")])
    assert rc == 0 and "affine" in capsys.readouterr().out


def test_user_errors_exit_2_without_traceback(tmp_path):
    (tmp_path / "bad.json").write_text('{"transform": [[1, 0], [0, 1]]}')
    (tmp_path / "p.csv").write_text("1,2,3\n4,5,6\n7,8,10\n3,1,4\n")
    for args in (["register", str(tmp_path / "missing.csv")],
                 ["register", str(tmp_path / "p.csv"), "--init", str(tmp_path / "bad.json")],
                 ["register", str(tmp_path / "p.csv"), "--atlas", str(tmp_path / "no.stl")]):
        proc = subprocess.run([sys.executable, "-m", "kneenav", *args], capture_output=True,
                              text=True)
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.startswith("error: ") and "Traceback" not in proc.stderr


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "register" in capsys.readouterr().out


def test_demo_runs_end_to_end(capsys):
    assert main(["demo", "--points", "300", "--seed", "3"]) == 0
    text = capsys.readouterr().out
    assert "rigid" in text and "affine" in text and "Knee centre ML" in text
    rms = [float(line.split()[1]) for line in text.splitlines()
           if line.split()[:1] in (["rigid"], ["affine"]) and "RMS" not in line
           and line.split()[1][0].isdigit()]
    assert len(rms) == 2 and rms[1] <= rms[0] and rms[1] < 1.5  # MRI staircase vs CT atlas
