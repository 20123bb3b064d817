"""Physics-informed neural network (PINN) prediction models of the quadrotor.

* :mod:`~mpc_pinn.pinn.network` — the network (17 -> 13) in two structures, with normalisation;
* :mod:`~mpc_pinn.pinn.losses` — collocation sampling, physics loss and data loss;
* :mod:`~mpc_pinn.pinn.data` — closed-loop flights that produce (x, u, x_next) samples;
* :mod:`~mpc_pinn.pinn.train` — offline training from physics plus flown data;
* :mod:`~mpc_pinn.pinn.checkpoint` — versioned, shape-checked checkpoints.
"""
