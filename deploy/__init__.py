"""Running the system: the zforce CLI, the launcher, the recorder, router, replay."""
