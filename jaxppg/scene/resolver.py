"""Mitsuba 3's file resolver: the folders a relative file name is looked up in, in order."""
import os


class FileResolver:
    """Folders searched in order; the first that holds a name wins."""

    def __init__(self, folders):
        self.folders = list(folders)

    def prepend(self, folder):
        """Search ``folder`` before the others (Mitsuba's ``<path>``)."""
        self.folders.insert(0, folder)

    def with_first(self, folder) -> "FileResolver":
        """A copy that searches ``folder`` first (Mitsuba's resolver for an included file)."""
        return FileResolver([folder, *self.folders])

    def resolve(self, name: str) -> str:
        """The first existing ``folder/name``; ``name`` itself when absolute or not found."""
        if not os.path.isabs(name):
            for folder in self.folders:
                candidate = os.path.join(folder, name)
                if os.path.exists(candidate):
                    return candidate
        return name

    def describe(self) -> str:
        """The folders for messages: ``"a", "b"``."""
        return ", ".join(f'"{folder or "."}"' for folder in dict.fromkeys(self.folders))
