"""The one exception type users see: bad scenes, files and options."""


class JaxppgError(Exception):
    """Bad input (scene file, mesh, option). The CLI prints the message alone and exits 2."""


class SceneError(JaxppgError):
    """A scene file that cannot be loaded; the message names the file, line and element."""

    @classmethod
    def at(cls, path, line, element, message):
        """``SceneError("scene.xml:12: <bsdf type='foo'>: message")``."""
        where = f"{path}:{line}" if line else f"{path}"
        return cls(f"{where}: {element}: {message}" if element else f"{where}: {message}")
