"""Recordings: the crash-safe writer, the validating readers (own format and TUM)."""
from .codec import RecordingError
from .reader import RecordingReader, TumReader, open_recording
from .writer import RecordingWriter

__all__ = ["RecordingError", "RecordingReader", "RecordingWriter", "TumReader", "open_recording"]
