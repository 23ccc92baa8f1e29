"""PyBullet worlds for the paper's experiments: robots, scripted demonstrators, task scores.

    from corr_transfer.sim.experiments import EXPERIMENTS, SimWorld
    exp = EXPERIMENTS["B"]
    demo = exp.demonstrate(exp.train_tasks()[0])         # a corr_transfer Demonstration
    outcome = exp.execute(task, "base", times, states)    # run a trajectory, score the task

No ROS here: the bridge node wraps SimWorld.
"""
