"""``python -m pcam`` is the Rust command itself: the record, the files, the help text and the
exit codes of ``python -m pcam register`` are those of ``target/release/pcam register``."""

import json
import re
import subprocess
import sys


import pcam
from conftest import SOURCE, TARGET, absent, cli_binary

# Quick on the bundled model (one network pass), and still its input convention and ICP.
FAST = ["--rotation-search", "none", "--threads", "2"]


def rust_command():
    exe = cli_binary()
    if not exe.is_file():
        absent("pcam-bin", f"the Rust command {exe} is not built (cargo build --release -p pcam-cli)")
    return [str(exe)]


def python_command():
    return [sys.executable, "-m", "pcam"]


def run(cmd, *args):
    return subprocess.run([*cmd, *map(str, args)], capture_output=True, text=True, timeout=600)


def as_pcam(text):
    """``text`` with the program named ``pcam`` (usage lines name it as it was called)."""
    return re.sub(r"python -m pcam\b", "pcam", text)


def without_timings(record):
    record = dict(record)
    assert set(record.pop("timings_s")) >= {"load_model", "total"}
    return record


def test_python_m_pcam_register_writes_the_commands_record_and_files(tmp_path):
    # The wheel built from this repository always carries models/pcam-default.safetensors.
    assert pcam.has_bundled_model(), "the wheel lacks its bundled model"
    outputs = {}
    for label, cmd in (("rust", rust_command()), ("python", python_command())):
        out = tmp_path / label
        out.mkdir()
        proc = run(cmd, "register", SOURCE, TARGET, "-o", out / "T.json", *FAST,
                   "--save-matches", out / "m.tsv", "--transformed", out / "moved.npy")
        assert proc.returncode == 0, proc.stderr
        outputs[label] = (proc, out)
    (rust, rust_dir), (py, py_dir) = outputs["rust"], outputs["python"]
    a = json.loads((rust_dir / "T.json").read_text())
    b = json.loads((py_dir / "T.json").read_text())
    assert without_timings(a) == without_timings(b)
    assert list(a) == list(b)
    for name in ("m.tsv", "moved.npy"):
        assert (rust_dir / name).read_bytes() == (py_dir / name).read_bytes(), name
    # Piped stdout is the record, as in the file (timings aside).
    assert without_timings(json.loads(py.stdout)) == without_timings(b)
    assert py.stderr == rust.stderr


def test_python_m_pcam_has_the_commands_help_and_exit_codes(tmp_path):
    rust, py = rust_command(), python_command()
    for args in (["register", "--help"], ["--help"], ["models", "--help"]):
        a, b = run(rust, *args), run(py, *args)
        assert (a.returncode, b.returncode) == (0, 0), args
        # The usage lines name the program as it was called.
        assert as_pcam(b.stdout) == a.stdout, args
    # A usage error (clap's 2) and a failed run (1, one error line) alike.
    for args in (["register", SOURCE], ["register", SOURCE, tmp_path / "missing.ply"],
                 ["register", SOURCE, TARGET, "--voxel", "-1"], ["register", SOURCE, TARGET, "--top", "x"]):
        a, b = run(rust, *args), run(py, *args)
        assert a.returncode in (1, 2) and b.returncode == a.returncode, (args, a.stderr, b.stderr)
        assert as_pcam(b.stderr) == a.stderr, args
        assert not (tmp_path / "missing.ply").exists()
