"""The plant: the MuJoCo model (``mujoco_plant``), its MJCF (``mjcf``), the disturbances the
controller does not know (``disturbances``) and the plants' default scenarios (``scenarios``)."""
