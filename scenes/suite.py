"""The benchmark suite's standard scenes (issue 36), in the order the suite reports them: each a scene file in
this folder whose `description` says in one line what it stresses. The suite's runs set camera.resolution and
may add scenes of their own; tests/test_suite_scenes.py checks that each scene is what its name claims."""

SUITE = (
    "suite_frontlit",  # the base case: the figure-4 cumulus, sun behind the viewer
    "suite_backlit",  # sun ahead
    "suite_switch",  # 3 degrees from the SVS case switch
    "suite_vdb",  # the shipped OpenVDB file
    "suite_stratus",  # a thin wide layer
    "suite_dense",  # extinction x10
    "suite_wispy",  # extinction x0.1
    "suite_widefield",  # fov 95, close to the cloud
    "suite_large",  # 256x256x128
    "suite_hg",  # Henyey-Greenstein g = 0.8
)
