"""The README's "Use it in your project" snippet runs as it is, and stays short."""
import re
import subprocess
import sys

from conftest import ROOT, ROOT_ENV


def test_the_use_it_in_your_project_snippet_runs_as_printed():
    text = open(f"{ROOT}/README.md", encoding="utf-8").read()
    section = text[text.index("## Use it in your project"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    assert len(code.strip().splitlines()) <= 20
    r = subprocess.run([sys.executable, "-c", code], cwd="/", env=ROOT_ENV, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert re.fullmatch(r"loss \d+\.\d\d, action \[2, 7\], chunk \[2, 16, 7\]\n", r.stdout), r.stdout
