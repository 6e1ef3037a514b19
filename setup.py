"""
Build customisation: everything else is declared in setup.cfg / pyproject.toml.

Two files have to land in places that setuptools does not put them by itself:

- ``sb3_pomp_zoo_hook.pth`` at the top of site-packages, so that ``python -m rl_zoo3.train --algo pomp`` works
  after an install (see ``sb3_pomp_zoo_hook.py``). setuptools' editable installs (PEP 660) ignore files in
  ``build_lib`` and install no extra ``.pth`` file, so in editable mode the file is written into the editable
  wheel being assembled instead (``install_lib`` of the ``install`` command is that wheel's root there).
- ``hyperparams/*.yml`` (top level of the repository) as ``sb3_pomp/hyperparams/*.yml`` in normal installs.
  Editable installs read them from the source tree (see ``sb3_pomp.zoo.pomp_config_path``).
"""

from __future__ import annotations

import os
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
HOOK_PTH = "sb3_pomp_zoo_hook.pth"
HYPERPARAMS_DIR = "hyperparams"


class build_py_with_zoo_hook(build_py):  # noqa: N801 (setuptools command naming)
    """``build_py`` that also ships the zoo start-up hook ``.pth`` and the hyper-parameter YAML files."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            install_lib = self.get_finalized_command("install").install_lib
            if install_lib:
                self.mkpath(install_lib)
                self.copy_file(str(HERE / HOOK_PTH), os.path.join(install_lib, HOOK_PTH))
            return
        self.copy_file(str(HERE / HOOK_PTH), os.path.join(self.build_lib, HOOK_PTH))
        target = os.path.join(self.build_lib, "sb3_pomp", HYPERPARAMS_DIR)
        self.mkpath(target)
        for yml in sorted((HERE / HYPERPARAMS_DIR).glob("*.yml")):
            self.copy_file(str(yml), os.path.join(target, yml.name))

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outputs = list(super().get_outputs(include_bytecode))
        if not getattr(self, "editable_mode", False):
            outputs.append(os.path.join(self.build_lib, HOOK_PTH))
            outputs += [
                os.path.join(self.build_lib, "sb3_pomp", HYPERPARAMS_DIR, yml.name)
                for yml in sorted((HERE / HYPERPARAMS_DIR).glob("*.yml"))
            ]
        return outputs


setup(cmdclass={"build_py": build_py_with_zoo_hook})
