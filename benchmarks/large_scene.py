"""A generated Mitsuba 3 scene of about a million triangles, for the large-scene benchmarks.

A closed room (a ``cube`` seen from inside) lit by a ceiling ``rectangle`` light holds
displaced, subdivided spheres: an icosphere of ``subdivisions`` levels (20 · 4^s faces; 6 gives
82k, 7 gives 328k, 8 gives 1.31M triangles, split over the spheres) whose vertices are moved
along their normals by a sum of sines, written as binary PLY with vertex normals.

    python benchmarks/large_scene.py OUT_FOLDER [--subdivisions 8] [--spheres 4]
"""
import argparse
from pathlib import Path

import numpy as np
import trimesh

SCENE = """<scene version="3.0.0">
    <default name="spp" value="16"/>
    <default name="res" value="128"/>
    <integrator type="path"><integer name="max_depth" value="6"/></integrator>
    <sensor type="perspective">
        <float name="fov" value="50"/>
        <transform name="to_world"><lookat origin="0, 0.2, 3.6" target="0, -0.2, 0" up="0, 1, 0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm"><integer name="width" value="$res"/><integer name="height" value="$res"/>
            <rfilter type="box"/></film>
    </sensor>
    <bsdf type="diffuse" id="wall"><rgb name="reflectance" value="0.7, 0.7, 0.65"/></bsdf>
    <shape type="cube">
        <transform name="to_world"><scale value="4"/></transform>
        <boolean name="flip_normals" value="true"/>
        <ref id="wall"/>
    </shape>
    <shape type="rectangle">
        <transform name="to_world"><rotate x="1" angle="90"/><translate y="3.99"/></transform>
        <emitter type="area"><rgb name="radiance" value="8, 8, 8"/></emitter>
    </shape>
{spheres}</scene>
"""

SPHERE = """    <shape type="ply">
        <string name="filename" value="{name}"/>
        <bsdf type="{bsdf}"/>
    </shape>
"""


def displaced_sphere(subdivisions, centre, radius, phase):
    """An icosphere with vertices pushed along their normals by ``0.06 r`` times a sum of
    sines of the position (a bumpy, smooth-shaded surface)."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    v = m.vertices
    bump = (np.sin(9 * v[:, 0] + phase) * np.sin(11 * v[:, 1]) * np.sin(7 * v[:, 2] + 2 * phase)
            + 0.5 * np.sin(23 * v[:, 1] + phase))
    m.vertices = centre + radius * v * (1 + 0.06 * bump)[:, None]
    return m


def write_large_scene(folder, subdivisions=8, spheres=4):
    """Write ``scene.xml`` and its PLY files into ``folder``; returns the XML path and the
    triangle count. The spheres share ``20 · 4^subdivisions`` faces."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    per = max(0, subdivisions - int(round(np.log(spheres) / np.log(4))))
    shapes, faces = [], 12 * 2 + 2
    for k in range(spheres):
        angle = 2 * np.pi * k / spheres
        centre = np.array([1.6 * np.cos(angle), -0.9 + 0.3 * (k % 2), 1.6 * np.sin(angle) - 0.6])
        m = displaced_sphere(per, centre, 0.75, phase=k)
        name = f"sphere{k}.ply"
        m.export(folder / name, encoding="binary", vertex_normal=True)
        faces += len(m.faces)
        shapes.append(SPHERE.format(name=name, bsdf="diffuse" if k % 2 == 0 else "roughconductor"))
    path = folder / "scene.xml"
    path.write_text(SCENE.replace("{spheres}", "".join(shapes)))
    return path, faces


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out")
    ap.add_argument("--subdivisions", type=int, default=8)
    ap.add_argument("--spheres", type=int, default=4)
    args = ap.parse_args()
    path, faces = write_large_scene(args.out, args.subdivisions, args.spheres)
    print(f"{path}: {faces} triangles")


if __name__ == "__main__":
    main()
