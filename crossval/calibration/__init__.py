"""Calibration of a fast simulator to the reference (`drc calibrate`): a backend's own options
(`sim.mujoco.*`, `sim.warp.*`; the table of what may be fitted is `sims.fittable`) are fitted
so identical scripted episodes give the reference's labels.

- `config`: the `[calibrate]` section and the three-set protocol (fit, choose, report), and
  the `[calibration]` provenance a calibrated config carries;
- `loss`: the objective and the agreement summary;
- `episodes`: running a config's episodes of a set; `cache`: the reference's labels on disk;
- `search`: CMA-ES, resumable; `run`: the whole run; `report`, `config_file`: what it writes.
"""
