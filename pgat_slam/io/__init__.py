"""Input and output: scan readers (``datasets``), pose files (``poses``), the rules that keep a user's files safe
(``output_files``, ``output_folder``), plots, the Rerun recording (``visualization``) and progress lines
(``progress``)."""
