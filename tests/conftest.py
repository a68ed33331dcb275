"""Shared test set-up: headless EGL before anything imports MuJoCo or robosuite."""

from libero_ivra.sim.rendering import configure_headless

configure_headless()
