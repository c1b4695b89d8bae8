"""The synthetic nuScenes-format dataset generator: scene plans (:mod:`.scene`), the six-camera rig
(:mod:`.rig`), the z-buffered renderer (:mod:`.render`, :mod:`.ground`, :mod:`.shapes`), the lidar
stand-in (:mod:`.lidar`) and the devkit tables (:mod:`.tables`), written by :mod:`.writer` in worker
processes that stop on Ctrl-C and report a dead worker (:mod:`.workers`), into a staging folder that is
moved into place when complete (:mod:`.staging`).

Only the ``polarbev synthetic`` command, the demo and tests import it; the reader
(:class:`polarbev.data.NuScenesBEV`) does not.
"""

from polarbev.data.synthetic.writer import (
    VERSION,
    render_sample,
    scene_names,
    visible_fractions,
    write_synthetic_dataset,
)

__all__ = ["VERSION", "render_sample", "scene_names", "visible_fractions", "write_synthetic_dataset"]
