"""Closed-loop trials with ArduSub SITL (DESIGN.md "Closed loop with ArduSub SITL").

``python -m companion.sitl_trials --ardusub PATH [--trial NAME]``: each trial starts SITL,
`setup-autopilot --reboot` and the companion on ``--source sitl``, flies the simulated ROV
from a ground-station link and prints its figures against the targets of issue 13. One
module per trial (``run(ardusub, out_dir, **options) -> TrialResult``); add a trial by
adding its module name to ``TRIALS``.
"""

TRIALS = ("readiness", "station", "transect", "altitude", "murk", "follow", "follow_murk",
          "sway")
