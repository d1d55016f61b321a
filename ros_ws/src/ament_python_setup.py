"""The one setup.py of every ament_python package in this workspace (each package's setup.py
is a symlink to this file). Name, version, description, maintainer and license come from the
package's package.xml; console scripts from its setup.cfg ([options.entry_points]); the code
is the repository's top-level package of the same name, symlinked into the package folder."""

import xml.etree.ElementTree as ET
from pathlib import Path

from setuptools import find_packages, setup

# Not resolved: the symlink's own folder is the package being built.
here = Path(__file__).parent
manifest = ET.parse(here / "package.xml").getroot()
name = manifest.findtext("name")
maintainer = manifest.find("maintainer")

setup(
    name=name,
    version=manifest.findtext("version"),
    packages=find_packages(where=str(here), include=[name, f"{name}.*"]),
    package_data={name: ["schemas/*.json"]} if name == "msgs_json" else {},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{name}"]),
        (f"share/{name}", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer=maintainer.text,
    maintainer_email=maintainer.get("email"),
    description=manifest.findtext("description"),
    license=manifest.findtext("license"),
)
