fn main() -> anyhow::Result<()> {
    robot_agent::cli::main()
}
