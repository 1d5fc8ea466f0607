"""The MuJoCo digital twin of the paper's two-wheeled robot.

    from twin.scenario import load_scenario
    from twin.sim import Simulation
    result = Simulation(load_scenario("hypotrochoid")).run()
    result.metrics["lateral_error_final_m"]

Modules: `model` (loading, ids, parameters), `firmware` (the dsPIC's wheel PIDs),
`sim` (the multi-rate loop), `disturbances`, `scenario`, `metrics`, `outputs`, `cli`.
"""
