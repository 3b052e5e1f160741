"""The server-rendered pages (Jinja2, autoescaped): the enrolment link's answers."""
