"""The `kitti` preset's world: KITTI's HDL-64E (`synthetic.hdl64e`) on KITTI-like scenes.

- `sim`: writes one sequence (scene kind and ego behaviour per sequence id, mount, pose jitter);
- `world`: `build_kitti_world`, the scene plus traffic animated per frame (`KittiWorld`);
- `scene`: residential, city and highway cross-sections per stretch and their static props;
- `ground`: the height field with embankments and the per-band ground classes;
- `props`: trees, houses, facades, fences, poles, signs and other static props;
- `traffic`: who drives, parks and walks where.

The things' part models (cars, persons, cyclists, ...) are in `synthetic.objects`.
"""
