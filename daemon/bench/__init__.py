"""The guided commands at the bench: the shared workflow, the three flows, the guide, install."""
