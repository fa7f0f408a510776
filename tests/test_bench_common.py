"""bench/common.py's helpers that need no GPU."""
import sys
from pathlib import Path

from bench.common import build_in_parallel

ROOT = Path(__file__).resolve().parent.parent


def test_build_in_parallel_runs_every_command_from_the_repository_root_and_returns_exit_codes(tmp_path, capsys):
    commands = [[sys.executable, "-c", f"import os, sys; open({str(tmp_path / f'{i}.txt')!r}, 'w').write("
                 f"os.getcwd() + ' ' + os.environ['TORCHINDUCTOR_AUTOTUNE_LOCAL_CACHE']); sys.exit({i})"]
                for i in range(4)]
    assert build_in_parallel(commands, workers=2, budget_s=60, what="four") == [0, 1, 2, 3]
    assert all((tmp_path / f"{i}.txt").read_text() == f"{ROOT} 0" for i in range(4))
    printed = capsys.readouterr().out
    assert "built four: 4 in 2 processes" in printed and "(3 with an error or out of time)" in printed


def test_build_in_parallel_kills_what_outlasts_its_budget_and_starts_nothing_after_it():
    sleep = [sys.executable, "-c", "import time; time.sleep(30)"]
    quick = [sys.executable, "-c", "pass"]
    assert build_in_parallel([quick, sleep, quick], workers=1, budget_s=3, what="three") == [0, None, None]
