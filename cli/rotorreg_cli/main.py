import click

@click.group()
def main():
    """rotorreg (placeholder)."""
