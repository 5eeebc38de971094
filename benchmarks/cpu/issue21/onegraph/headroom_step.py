"""../plate/step_cpu_time.py with the CPU particle head-room (`model.CPU_PARTICLE_HEADROOM`) set
first. usage: python headroom_step.py HEADROOM SCENE WARMUP STEPS OUT.json"""
import os
import runpy
import sys

from csm_ros.solver.data import model

model.CPU_PARTICLE_HEADROOM = float(sys.argv[1])
sys.argv = [sys.argv[0]] + sys.argv[2:]
runpy.run_path(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "plate", "step_cpu_time.py"),
               run_name="__main__")
