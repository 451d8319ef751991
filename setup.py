"""ament_python / pip packaging of surfemb-ros (the ROS package is named ``surfemb_ros``)."""

from glob import glob

from setuptools import find_packages, setup

package_name = "surfemb_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["surfemb_core", "surfemb_core.*",
                                    "surfemb_ros", "surfemb_ros.*"]),
    package_data={"surfemb_core": ["assets/*", "assets/**/*"], "surfemb_ros": ["config/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="surfemb-ros developers",
    maintainer_email="surfemb-ros@users.noreply.github.com",
    description="SurfEmb 6D object pose estimation as a ROS 2 package",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "surfemb = surfemb_core.cli:main",
            "surfemb_node = surfemb_ros.node:main",
        ],
    },
)
