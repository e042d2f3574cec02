"""Re-record this machine's entry of tests/engine_pins.json: ``python -m tests.record_engine_pins``.

Run it after a change that is meant to move the presets' numbers (and say why in the commit), once per torch
CPU capability this machine has (``ATEN_CPU_CAPABILITY=avx2`` / ``=default`` give the lower ones): it rewrites
only the entry of the capability it runs under (after a torch upgrade the other entries are stale: re-record
each on a machine that has it).
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import torch

from tests.test_engines import PINS, preset_numbers

PINS_FILE = Path(__file__).with_name("engine_pins.json")


def main() -> None:
    torch.set_num_threads(1)
    capability = torch.backends.cpu.get_cpu_capability()
    entry = {}
    for name in PINS["capabilities"]["AVX512"]:
        with tempfile.TemporaryDirectory(prefix="pins-") as folder:
            entry[name] = preset_numbers(name, Path(folder))
    PINS["capabilities"][capability] = entry
    PINS["torch"] = torch.__version__
    PINS_FILE.write_text(json.dumps(PINS, indent=1) + "\n")
    print(f"recorded {capability} (torch {torch.__version__}) in {PINS_FILE}")


if __name__ == "__main__":
    main()
