"""The humanoid body: the MuJoCo model, differentiable forward kinematics, and demonstration features (App. A)."""
