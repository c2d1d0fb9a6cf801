"""The core: State and Frame, Params and Config, diagnostics, errors, and the vocabulary of the
pair formulas. Imports nothing else of jaxsand."""
