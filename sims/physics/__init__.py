"""The physics study's world: scenes, camera, push controller, the MJX and the native MuJoCo
engines, the loop of one trial and the batched runner (docs/physics.md). The arm itself is
`robots` (its description and kinematics)."""
