"""ament_python package csm_ros (also pip-installable: `pip install .`)."""

from glob import glob

from setuptools import find_packages, setup

package_name = "csm_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={"csm_ros.scenes": ["data/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/msg_examples", glob("msg_examples/*.yaml")),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
        ("share/" + package_name + "/rviz", glob("rviz/*.rviz")),
    ],
    # ROS 2 itself is not listed: on a ROS install it comes from the distribution (rosdep),
    # on the pip path from requirements-ros.txt.
    install_requires=["setuptools", "numpy", "pyyaml", "warp-lang>=1.19", "trimesh", "matplotlib", "viser", "rosbags"],
    zip_safe=True,
    maintainer="csm_ros developers",
    maintainer_email="csm_ros@example.com",
    description="Clustered shape matching with plasticity and fracture on Warp, as a ROS 2 node",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "csm_node = csm_ros.ros.node:main",
            "csm_snapshot = csm_ros.ros.snapshot:main",
            "csm_bench = csm_ros.bench.cli:main",
            "csm_sim = csm_ros.headless:main",
            "csm_view = csm_ros.view.viewer:main",
            "csm_record = csm_ros.ros.recording:main",
            "csm_gripper = csm_ros.demo.gripper:main",
        ],
    },
)
