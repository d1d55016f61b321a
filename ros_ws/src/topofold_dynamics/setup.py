"""colcon build (ament_python) of topofold_dynamics; its code is symlinked from the repo."""

from setuptools import find_packages, setup

package_name = "topofold_dynamics"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=[package_name, f"{package_name}.*"]),
    package_data={"msgs_json": ["schemas/*.json"]} if package_name == "msgs_json" else {},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package_name}"]),
        (f"share/{package_name}", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="TopoFold team",
    maintainer_email="team@topofold.dev",
    description="Corrective and predictive GNNs and the deformation Jacobian",
    license="Apache-2.0",
    entry_points={"console_scripts": []},
)
