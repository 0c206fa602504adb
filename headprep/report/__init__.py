"""The HTML report and the text summaries: collect cached outputs, draw the tables and pages."""
