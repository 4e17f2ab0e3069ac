"""Hardware layer for driving a real arm with the same planner (not built yet).

Planned shape (see the project map in README.md): nothing here is traced; one module
converts the robot's messages (point clouds, joint states, force-torque readings) to the
arrays that ``miil_jax.perception`` and ``miil_jax.planner`` take, and one executes a
``perception.push_geometry`` push with a force limit. No issue has asked for it yet.
"""
