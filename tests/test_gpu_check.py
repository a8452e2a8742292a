"""The GPU check is ready for a lent device without one: the wheel list parses, the assets wheel is
repacked to Atari's ROMs with a RECORD that matches, and every command of experiments/gpu_check.sh
parses with the real argument parsers (nothing is downloaded or trained here)."""

import base64
import hashlib
import shlex
import subprocess
import sys
import zipfile
from pathlib import Path

import tyro

ROOT = Path(__file__).parent.parent
sys.path.insert(0, str(ROOT / "experiments"))
import gpu_wheels  # noqa: E402

SCRIPT = ROOT / "experiments" / "gpu_check.sh"


def test_the_wheel_list_parses_and_names_envpool_and_its_assets():
    reqs = gpu_wheels.requirements()
    names = {r.split("=")[0].split("<")[0].split(">")[0] for r in reqs}
    assert {"envpool", "envpool-assets", "gymnasium", "tyro", "pytest", "hypothesis"} <= names
    assert gpu_wheels.main(["--check"]) == 0


def test_the_assets_wheel_keeps_atari_and_a_matching_record(tmp_path):
    w = tmp_path / "envpool_assets-0.4.1-py3-none-any.whl"
    files = {"envpool_assets/__init__.py": b"x = 1\n", "envpool_assets/atari/roms/pong.bin": b"\x01" * 100,
             "envpool_assets/mujoco/assets/big.xml": b"\x02" * 5000, "envpool_assets/vizdoom/maps/a.wad": b"\x03" * 900,
             "envpool_assets-0.4.1.dist-info/METADATA": b"Name: envpool-assets\n"}
    with zipfile.ZipFile(w, "w") as z:
        for n, d in files.items():
            z.writestr(n, d)
        z.writestr("envpool_assets-0.4.1.dist-info/RECORD", "".join(f"{n},,\n" for n in files))
    before, after = gpu_wheels.trim_assets(w)
    assert after < before
    with zipfile.ZipFile(w) as z:
        names = set(z.namelist())
        record = z.read("envpool_assets-0.4.1.dist-info/RECORD").decode().splitlines()
        assert names == {"envpool_assets/__init__.py", "envpool_assets/atari/roms/pong.bin", "envpool_assets/vizdoom/maps/TRIMMED",
                         "envpool_assets-0.4.1.dist-info/METADATA", "envpool_assets-0.4.1.dist-info/RECORD"}
        for row in record:
            name, digest, size = row.rsplit(",", 2)
            assert name in names
            if name.endswith("RECORD"):
                continue
            data = z.read(name)
            want = "sha256=" + base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
            assert (digest, int(size)) == (want, len(data))


def farc_commands(out_dir: Path) -> list[list[str]]:
    """The `python3 -m farc_jax.cli ...` commands of the script, with OUT_DIR filled in and the pipes cut."""
    cmds = []
    for line in SCRIPT.read_text().splitlines():
        if line.startswith("python3 -m farc_jax.cli "):
            line = line.split(" 2>&1")[0].split(" | ")[0].replace('"$OUT_DIR', f'"{out_dir}')
            cmds.append(shlex.split(line)[3:])
    return cmds


def test_the_script_s_commands_parse(tmp_path):
    from farc_jax.commands import bench
    from farc_jax.commands import train as train_cmd

    assert subprocess.run(["bash", "-n", str(SCRIPT)]).returncode == 0
    cmds = farc_commands(tmp_path)
    assert [c[0] for c in cmds] == ["train", "bench"]
    cfg, name, resume = train_cmd.parse_args(cmds[0][1:])
    cfg.validate()
    per_iter = cfg.env.num_envs * cfg.rollout_len * cfg.env.frames_per_step
    assert name == "paper" and resume is None and cfg.method == "far" and cfg.far.capacity == 800
    assert cfg.total_frames == 2 * per_iter  # two iterations, as the script's header says
    bench_cfg = tyro.cli(bench.BenchConfig, args=cmds[1][1:]).validate()
    assert (bench_cfg.num_envs, bench_cfg.rollout_len, bench_cfg.capacity) == (32, 128, 800)
    tests = [t for line in SCRIPT.read_text().splitlines() if line.startswith("python3 -m pytest")
             for t in shlex.split(line.split(" 2>&1")[0]) if t.startswith("tests/")]
    assert tests and all((ROOT / t).exists() for t in tests)
