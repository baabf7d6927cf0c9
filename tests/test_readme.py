"""Every Python block of the README and of the pages in docs/ runs on its own, as a script, and
prints what the text says."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
BLOCKS = [block for page in PAGES for block in re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S)]


def test_the_readme_has_python_blocks():
    assert len(re.findall(r"```python\n", README.read_text())) >= 2
    assert len(BLOCKS) >= 3  # and the pages it links to


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_block_runs_as_a_script(index, tmp_path):
    script = tmp_path / f"block_{index}.py"
    script.write_text(BLOCKS[index])
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip(), "a README block should print what its text says"


def test_the_math_block_prints_the_squeeze(tmp_path):
    """The second block's comment: the centre robot is squeezed, the outer ones are not."""
    block = next(b for b in BLOCKS if "qp.solve" in b)
    script = tmp_path / "squeeze.py"  # not math.py: it would shadow the standard library
    script.write_text(block)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, check=True).stdout
    assert "[ True False  True]" in out


def test_ci_runs_exactly_the_readme_test_command():
    """CI's last line is the README's test command (the part after the install)."""
    blocks = re.findall(r"```bash\n(.*?)```", README.read_text(), flags=re.S)
    install_and_test = next(b for b in blocks if "pytest" in b).strip()
    readme_command = install_and_test.split("&&")[-1].strip()
    ci_lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines() if line.strip()]
    assert ci_lines[-1] == readme_command
    assert "-n" in readme_command.split()  # the suite runs on every core (pytest-xdist)
