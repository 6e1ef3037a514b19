"""
``python -m sb3_pomp.zoo``: show whether ``--algo pomp`` is available to the RL Zoo in this environment.

``python -m sb3_pomp.zoo --install-pth`` writes the start-up hook file ``sb3_pomp_zoo_hook.pth`` into this
interpreter's site-packages. ``pip install`` (normal or editable) already does it; this is the fallback for
installs made another way (e.g. ``PYTHONPATH`` pointing at a source tree).
"""

from __future__ import annotations

import argparse
import sys
import sysconfig
from pathlib import Path

PTH_NAME = "sb3_pomp_zoo_hook.pth"
PTH_LINE = "import sb3_pomp_zoo_hook; sb3_pomp_zoo_hook.install()\n"


def _hook_active() -> bool:
    return any(getattr(finder, "_sb3_pomp_zoo_hook", False) for finder in sys.meta_path)


def install_pth(site_packages: Path | None = None) -> Path:
    """
    Write the start-up hook ``.pth`` file.

    :param site_packages: Target directory (default: this interpreter's ``purelib``).
    :return: Path of the written file.
    """
    target = Path(site_packages or sysconfig.get_paths()["purelib"]) / PTH_NAME
    target.write_text(PTH_LINE)
    return target


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(prog="python -m sb3_pomp.zoo", description=__doc__.strip().splitlines()[0])
    parser.add_argument("--install-pth", action="store_true", help=f"write {PTH_NAME} into site-packages")
    args = parser.parse_args(argv)
    if args.install_pth:
        print(f"wrote {install_pth()}")
    hook_active = _hook_active()
    from sb3_pomp.zoo import is_registered, pomp_config_path, register

    print(f"start-up hook active: {hook_active}")
    register()
    print(f"'pomp' registered with rl_zoo3: {is_registered()}")
    print(f"default config for --algo pomp: {pomp_config_path()}")
    if not hook_active:
        print("`python -m rl_zoo3.train --algo pomp` needs the hook: reinstall sb3_pomp or run with --install-pth")
    return 0


if __name__ == "__main__":
    sys.exit(main())
