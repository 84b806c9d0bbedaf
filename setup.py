"""Maps the card's top-level folders into the `avatarbooth` namespace (DESIGN.md, Layout).

`nodes/` -> `avatarbooth.nodes`, `messages/` -> `avatarbooth.messages`, `launch/` ->
`avatarbooth.launch`, `assets/` -> `avatarbooth.assets`; sub-packages are found automatically,
so nothing installs a bare top-level `nodes` or `messages` package.
"""
from setuptools import find_packages, setup

MAPPING = {
    "avatarbooth": "avatarbooth",
    "avatarbooth.nodes": "nodes",
    "avatarbooth.messages": "messages",
    "avatarbooth.launch": "launch",
    "avatarbooth.assets": "assets",
}

packages = []
package_dir = {}
for package, folder in MAPPING.items():
    packages.append(package)
    package_dir[package] = folder
    for sub in find_packages(folder):
        packages.append(f"{package}.{sub}")
        package_dir[f"{package}.{sub}"] = f"{folder}/{sub.replace('.', '/')}"

setup(packages=packages, package_dir=package_dir)
