"""The serial side (issue: hardware in the loop). Empty until the HIL work lands."""
