"""dcuav: safe trajectory planning for quadrotor UAVs with the decomposition-coordination method."""
