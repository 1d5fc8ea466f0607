"""The MuJoCo digital twin of the paper's two-wheeled robot.

    from twin.scenario import load_scenario
    from twin.sim import Simulation
    result = Simulation(load_scenario("hypotrochoid")).run()
    result.metrics["lateral_error_final_m"]

Modules, by what they hold (docs/architecture.md, "The packages"):
- the run core: `config`, `scenario`, `model`, `plant`, `step` (the control step),
  `record`, `sim` (one robot), `batch` (N robots), `disturbances`, `kernel` and `cbuild`
  (the compiled plant and its build);
- the firmware plug-ins: `firmwares` (`dspic`, `ros_arduino_bridge`; the C firmware
  registers from `hil.cfirmware`);
- the outputs: `metrics`, `summary`, `outputs` (files), `plot`, `rerun_log`,
  `rerun_layout`, `rerun_viewers`;
- the studies: `many` (tune and sweep), `calibrate`, `excite`;
- `errors` and the CLI, `cli`.
"""
