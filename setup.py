"""Build step beyond pyproject.toml: the wheel carries the shipped examples (`suites/`,
`policies/`) as package data under `evagate/_examples/`, so `evagate examples DIR` works after a
plain `pip install`. Everything else is declared in pyproject.toml."""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent


class BuildPyWithExamples(build_py):
    def run(self):
        super().run()
        if self.editable_mode:  # an editable install reads the examples from the checkout itself
            return
        for part in ("suites", "policies"):
            target = Path(self.build_lib) / "evagate" / "_examples" / part
            shutil.rmtree(target, ignore_errors=True)
            shutil.copytree(HERE / part, target, ignore=shutil.ignore_patterns("__pycache__", ".*"))


setup(cmdclass={"build_py": BuildPyWithExamples})
