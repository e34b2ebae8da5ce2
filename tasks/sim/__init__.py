"""The simulation core: the Newton scene and its CPU Sim (``scene``), the floating gripper (``robot``), the motion layer
that turns a keyframe action into joint targets (``motion``), ``TaskEnv`` and the ``Task`` base (``base``), the cameras
(``cameras``), batched mujoco_warp worlds (``batch``) and the shared colours (``palette``)."""
