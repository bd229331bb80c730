"""Visualisation: rerun recordings and matplotlib report plots (the only place rerun/matplotlib are imported)."""
from ekalibr_torch.viz.frontend_log import log_frontend
from ekalibr_torch.viz.plots import plot_residuals
from ekalibr_torch.viz.rerun_log import log_calibration

__all__ = ["log_calibration", "log_frontend", "plot_residuals"]
