"""The robot, below both the simulated worlds (`sims`) and the hardware layer (`hw`): its
description (`description`: MJCF, joints, limits, the kinematic chain; NumPy only), its kinematics
(`kinematics`: FK, IK, push paths, the wrist camera's pose; JAX), the interface a driver offers
and the planner talks to (`interface`: `Robot`, `Driver` and a driver's optional abilities as
small protocols, commands, reports, errors) and the wrench buffer both drivers keep (`wrench`)."""
