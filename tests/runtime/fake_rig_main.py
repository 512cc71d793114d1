"""``servotune`` in a child process on the fake card, in real time (for the signal and crash tests).

    python -m tests.runtime.fake_rig_main STATE.json run CTRL.json --backend daq ...

The card's DAC state goes to ``STATE.json`` on every change (and is read back by the next
process), so a test can see what the card holds after this process is gone. Further card options
come as JSON in the environment variable ``SERVOTUNE_FAKE_CARD``.
"""

import json
import os
import sys

from tests.runtime.fake_daqmx import FakeCard, RealClock, install_globally


def main() -> int:
    state, argv = sys.argv[1], sys.argv[2:]
    # More card options as JSON in SERVOTUNE_FAKE_CARD, e.g. {"stalls": {"100": 30}, "hang_in_driver": true}.
    options = json.loads(os.environ.get("SERVOTUNE_FAKE_CARD", "{}"))
    if "stalls" in options:
        options["stalls"] = {int(k): float(v) for k, v in options["stalls"].items()}
    install_globally(FakeCard(clock=RealClock(), state_path=state, noise_lsb=1, **options))
    from servotune.cli import main as servotune

    return servotune(argv)


if __name__ == "__main__":
    raise SystemExit(main())
