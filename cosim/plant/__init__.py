"""The UAV world (plant), batched in torch; it takes the scenario's ``world`` section as it is.

Modules:

* :mod:`cosim.plant.world`: :class:`~cosim.plant.world.World`, E environments x N UAVs:
  reset, step (as named stages), observe, metrics, checkpoint state;
* :mod:`cosim.plant.kinematics`: point-mass integration with a speed limit, the action to
  acceleration map, the arrival-disc geometry;
* :mod:`cosim.plant.wind`: the ``none``, ``gaussian`` and ``ou`` wind models;
* :mod:`cosim.plant.starts`: start positions and destinations (uniform, clustered, crossing);
* :mod:`cosim.plant.reward`: the paper's reward (plus the optional collision penalty);
* :mod:`cosim.plant.contacts`: masked pair distances and contact onsets;
* :mod:`cosim.plant.metrics`: the episode metrics (``EpisodeMetrics``, ``summarize``);
* :mod:`cosim.plant.rng`: random draws from one generator or one per environment;
* :mod:`cosim.plant.pettingzoo`: a PettingZoo ``ParallelEnv`` over one environment.
"""

from cosim.mathkernels import warm_math_kernels

warm_math_kernels()  # before any batched cos/sin: see cosim.mathkernels
