"""Demo generation: the expert's episodes recorded to disk (``record``: ``generate``, ``ensure_demos``), their keyframes
(``keyframes``) and ``mg inspect``'s contact sheet (``sheet``)."""
