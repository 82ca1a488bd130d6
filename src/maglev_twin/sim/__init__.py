"""The MuJoCo simulation: model, step kernel, faults, twin, batches, comparisons."""

import mujoco


def _quiet_mujoco_log() -> None:
    """Turn off MuJoCo's default log output (process-wide): it prints warnings on stdout and
    appends them to MUJOCO_LOG.TXT in the current folder. The twin reads MuJoCo's warning
    counters (MjData.warning) instead and reports a divergence in the run's summary."""
    config = mujoco.MjLogConfig.get()
    config.logto_console = False
    config.logto_file = False
    config.set()


_quiet_mujoco_log()
