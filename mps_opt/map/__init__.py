"""Map geometry shared by every layer (proposals, factors, formulations, metrics): the
road-edge spatial index (:mod:`mps_opt.map.road_edges`). Depends only on numpy, scipy
and :mod:`mps_opt.spatial`."""
