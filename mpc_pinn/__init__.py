"""mpc_pinn: learning-based MPC for a simulated Crazyflie 2.0 quadrotor in wind.

The package flies a PyBullet Crazyflie through square and lemniscate trajectories in wind, with
a classic cascaded PID, a nominal-model MPC and, in later versions, an MPC whose prediction model
is a physics-informed neural network adapted online with continual backpropagation.
"""

__version__ = "0.1.0"
