raise ImportError("needs libfoo")
