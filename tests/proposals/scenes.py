"""Hand-made scenes for exact proposal tests: straight / turning lanes, a red light."""

from __future__ import annotations

import numpy as np

from mps_opt.data.types import (Lane, ObjectType, Polyline, RoadMap, Scenario, StopSign, Tracks,
                                TrafficLights)

STEPS = 91
NOW = 10
DT = 0.1


def straight(x0, x1, y=0.0, spacing=0.5):
    x = np.arange(x0, x1 + 1e-9, spacing)
    return np.stack([x, np.full_like(x, y), np.zeros_like(x)], -1)


def left_turn(x_start=50.0, radius=20.0, spacing=0.5):
    """A quarter circle from (x_start, 0) heading +x to (x_start + r, r) heading +y."""
    n = int(np.ceil(0.5 * np.pi * radius / spacing))
    a = np.linspace(-0.5 * np.pi, 0.0, n + 1)
    return np.stack([x_start + radius * np.cos(a), radius + radius * np.sin(a), np.zeros_like(a)], -1)


def make_scenario(lanes, agents, lights=None, road_edges=(), stop_signs=(), scenario_id="handmade"):
    """lanes: Lane objects. agents: (x, y, heading, speed, type) at NOW, moving at constant
    velocity over the history (future logged the same way). lights: list of (lane_id,
    state, stop_xy) held for every step."""
    n = len(agents)
    t = (np.arange(STEPS) - NOW) * DT
    x = np.zeros((n, STEPS))
    y = np.zeros((n, STEPS))
    vx = np.zeros((n, STEPS))
    vy = np.zeros((n, STEPS))
    h = np.zeros((n, STEPS))
    for i, (x0, y0, hd, sp, _) in enumerate(agents):
        vx[i], vy[i] = sp * np.cos(hd), sp * np.sin(hd)
        x[i], y[i], h[i] = x0 + vx[i] * t, y0 + vy[i] * t, hd
    ones = np.ones((n, STEPS))
    tracks = Tracks(x=x, y=y, z=np.zeros((n, STEPS)), length=4.5 * ones, width=2.0 * ones,
                    height=1.5 * ones, heading=h, vx=vx, vy=vy,
                    valid=np.ones((n, STEPS), dtype=bool),
                    object_id=np.arange(100, 100 + n),
                    object_type=np.array([a[4] for a in agents], dtype=np.int8))
    if lights:
        L = len(lights)
        tl = TrafficLights(
            lane_id=np.tile([lid for lid, _, _ in lights], (STEPS, 1)),
            state=np.tile([int(st) for _, st, _ in lights], (STEPS, 1)),
            stop_point=np.tile(np.array([[p[0], p[1], 0.0] for _, _, p in lights]), (STEPS, 1, 1)),
            valid=np.ones((STEPS, L), dtype=bool))
    else:
        tl = TrafficLights.empty(STEPS)
    road_map = RoadMap(lanes=tuple(lanes), road_edges=tuple(road_edges),
                       stop_signs=tuple(stop_signs))
    return Scenario(scenario_id=scenario_id, timestamps=np.arange(STEPS) * DT,
                    current_time_index=NOW, tracks=tracks, road_map=road_map,
                    traffic_lights=tl, sdc_index=0, tracks_to_predict=np.arange(n))


VEH = int(ObjectType.VEHICLE)
PED = int(ObjectType.PEDESTRIAN)
__all__ = ["Lane", "Polyline", "StopSign", "make_scenario", "straight", "left_turn", "VEH", "PED"]
