"""tomgs_formats: every on-disk layout tomgs reads or writes (the only package that knows file formats)."""
