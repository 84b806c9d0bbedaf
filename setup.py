"""Maps the card's top-level folders into the `avatarbooth` namespace (DESIGN.md, Layout).

`nodes/` -> `avatarbooth.nodes`, `messages/` -> `avatarbooth.messages`, `launch/` ->
`avatarbooth.launch`, `assets/` -> `avatarbooth.assets`; sub-packages are found automatically,
so nothing installs a bare top-level `nodes` or `messages` package.

One optional C extension, `avatarbooth.jpeg._turbo`: cropped and DCT-scaled JPEG decoding with
the system's libjpeg-turbo (Debian: `libjpeg62-turbo-dev`). It is optional: without the headers
or a C compiler the build skips it and `avatarbooth.jpeg` decodes with OpenCV instead
(`avatarbooth doctor` says which).
"""
from setuptools import Extension, find_packages, setup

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

turbo = Extension("avatarbooth.jpeg._turbo", sources=["avatarbooth/jpeg/_turbo.c"], libraries=["jpeg"],
                  extra_compile_args=["-O2"], optional=True)

setup(packages=packages, package_dir=package_dir, ext_modules=[turbo])
