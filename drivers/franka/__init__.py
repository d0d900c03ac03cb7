"""The Franka arm (FR3, Panda) through pylibfranka: the driver, its RT process, the Hand and the factory."""
