"""bench/common.py's helpers that need no GPU."""
import sys
from pathlib import Path

from bench.common import build_in_parallel

ROOT = Path(__file__).resolve().parent.parent


def test_build_in_parallel_runs_every_command_from_the_repository_root_and_returns_exit_codes(tmp_path):
    commands = [[sys.executable, "-c", f"import os, sys; open({str(tmp_path / f'{i}.txt')!r}, 'w').write(os.getcwd());"
                 f" sys.exit({i})"] for i in range(4)]
    assert build_in_parallel(commands, workers=2) == [0, 1, 2, 3]
    assert all((tmp_path / f"{i}.txt").read_text() == str(ROOT) for i in range(4))
