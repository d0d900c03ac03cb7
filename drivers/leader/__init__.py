"""The tabletop leader device on its serial link: the protocol, the link, the driver, its calibration and IMU filter."""
