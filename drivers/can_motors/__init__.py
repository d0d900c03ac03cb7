"""Arms of MIT-protocol motors on a CAN bus: the motor protocol, the bus, the follower arm and the leader arm."""
