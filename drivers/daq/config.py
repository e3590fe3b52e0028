"""Which NI-DAQmx physical channel is wired to what.

The model is part of the instrument's configuration (engine.config.DaqConfig, the [daq] section); it is named here
as well because the DAQ drivers are what it configures.
"""

from __future__ import annotations

from engine.config import DaqConfig

__all__ = ["DaqConfig"]
