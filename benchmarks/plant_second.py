"""Wall time of one simulated second of the paper's arm alone (1 kHz control periods,
default substeps and actuator lag, a constant torque). Run from the repository root:

    python benchmarks/plant_second.py

An absolute time on a shared machine is only indicative; benchmarks/run.py gives ratios.
"""

import time, numpy as np
from mbctl.robot import Robot
from mbctl.plant import Plant, PlantConfig
robot = Robot.load("robots/twolink.urdf")
plant = Plant(robot, PlantConfig(), 0.001)          # defaults: auto substeps, 0.5 ms actuator lag
print("substeps per 1 ms period:", plant.substeps)
u = np.array([0.01]); walls = []
for rep in range(7):
    plant.reset(robot.pose_for_output([-0.137]))
    t0 = time.perf_counter()
    for k in range(1000):                            # one simulated second at 1 kHz
        plant.step(u)
    walls.append(time.perf_counter() - t0)
print("one simulated second: median %.1f ms (min %.1f, max %.1f) over 7 runs" % (1e3*np.median(walls), 1e3*min(walls), 1e3*max(walls)))
