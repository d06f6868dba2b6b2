"""The control core: operator intent (teleop), the four-layer gate and its smoothing, arm IK,
hand retargeting, their compiled kernels and the tick that runs them (``pipeline``). Imports no
network adapter and no MuJoCo."""
