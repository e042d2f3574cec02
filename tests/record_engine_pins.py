"""Re-record one entry of tests/engine_pins.json: ``python -m tests.record_engine_pins [ENTRY]``.

Run it after a change that is meant to move the presets' numbers (and say why in the commit), on the CPU each
entry was recorded on (the file's "about" says which: ``AVX512`` an Intel Xeon, ``AVX2`` / ``DEFAULT`` an AMD
EPYC under ``ATEN_CPU_CAPABILITY=avx2`` / ``=default``). ENTRY defaults to torch's capability here; name it when
the CPU is not the entry's (an AMD EPYC with AVX-512 rounds like the ``AVX2`` entry, not the Intel ``AVX512`` one).
It rewrites only that entry; after a torch upgrade the others are stale: re-record each on its CPU.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import torch

from tests.test_engines import PINS, preset_numbers

PINS_FILE = Path(__file__).with_name("engine_pins.json")


def main() -> None:
    torch.set_num_threads(1)
    capability = sys.argv[1] if len(sys.argv) > 1 else torch.backends.cpu.get_cpu_capability()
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
