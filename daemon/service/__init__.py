"""The measurement service: the loop, its listeners, pedal points, Zenoh publishing, serving."""
