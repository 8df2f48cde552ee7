"""Sessions on disk: MCAP recording of the bus (raw messages and Foxglove drawings), reading,
inspection, replay and pictures."""
