"""Stage one: the implicit clothed template (paper 3.1). See README.md in this folder."""
