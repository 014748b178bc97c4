"""highway-env as a scene source: live episodes as Scenes, the road network as a WOMD-style roadgraph, and
recording episodes as WOMD-format scenes."""
