"""cumuliform for Blender: run a cumuliform scene in the background and import it as an animated cloud.

Made by ``cumuliform blender-addon``; install the zip in Edit > Preferences > Add-ons > Install. The panel is in
the 3D viewport's sidebar (N), tab Cumuliform.
"""

bl_info = {
    "name": "cumuliform clouds",
    "author": "cumuliform",
    "version": (0, 1, 0),
    "blender": (3, 4, 0),
    "location": "View3D > Sidebar > Cumuliform",
    "description": "Simulate growing cumulus clouds with cumuliform and import them as an animated OpenVDB volume "
                   "with its material, sun and camera",
    "category": "Import-Export",
}


def register():
    from . import ui

    ui.register()


def unregister():
    from . import ui

    ui.unregister()
