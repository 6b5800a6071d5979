"""Maps (SPEC §4.2): occupancy grids and obstacle lists in, safe regions and start/goal
problems out.

    from jaxlns.maps import import_map, query, save_map
    m = import_map("depot.yaml", robot_radius=0.2)      # jaxlns.map/1: regions and the grid
    problem = query(m, start=(2.0, 3.0), goal=(25.0, 12.0))
    save_map(m, "depot.json")

- :mod:`jaxlns.maps.formats`: the readers (ROS map_server YAML, Moving AI, images, .npy,
  jaxlns.obstacles/1);
- :mod:`jaxlns.maps.boxes`: erosion and the box cover of grids;
- :mod:`jaxlns.maps.iris`: IRIS regions among obstacle polygons;
- :mod:`jaxlns.maps.mapfile`: the map file and :func:`import_map`;
- :mod:`jaxlns.maps.query`: queries and Moving AI scenarios;
- :mod:`jaxlns.maps.check`: the independent grid check of a plan.
"""

from jaxlns.maps.formats import MapError, Obstacles, Occupancy, read_source
from jaxlns.maps.mapfile import Map, import_map, load_map, map_from_dict, save_map
from jaxlns.maps.query import Scenario, query, read_scen, scen_problems

__all__ = [
    "Map", "MapError", "Obstacles", "Occupancy", "Scenario", "import_map", "load_map",
    "map_from_dict", "query", "read_scen", "read_source", "save_map", "scen_problems",
]
