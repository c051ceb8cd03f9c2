"""formation-sim: a PX4 stand-in. One simulated multirotor that speaks PX4's offboard MAVLink subset.

Shares no code with `agent` or `launcher`: they meet only through MAVLink, as agent and PX4 do.
In-process API (the launcher's lockstep mode): `sim.autopilot.SimAutopilot(config, transport, clock)`
with `config = sim.config.load_sim_config(scenario_path, vehicle_id)`; see `sim.autopilot`.
"""
